#!/usr/bin/env bash
# System set-up for the CALVIN suite. The default TinyRenderer path needs nothing beyond the pybullet wheel.
# The optional renderer="egl" needs libEGL (Mesa works without a GPU); install it only when asked for.
set -euo pipefail
if [[ "${CALVIN_EGL:-0}" == "1" ]] && ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
    flock /tmp/apt.lock apt-get install -y --no-install-recommends libegl1 libgl1
fi
exit 0
