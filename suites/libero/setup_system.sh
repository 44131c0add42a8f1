#!/usr/bin/env bash
# System libraries LIBERO needs for headless CPU rendering (EGL through Mesa llvmpipe; OSMesa as the
# fallback for MUJOCO_GL=osmesa). Idempotent: installs only what is missing. Run as root.
set -euo pipefail
PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglx-mesa0 libosmesa6)
missing=()
for p in "${PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
    echo "libero: system packages already installed"
    exit 0
fi
echo "libero: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
run() { if command -v flock >/dev/null; then flock /tmp/apt.lock "$@"; else "$@"; fi; }
run apt-get update -qq
run apt-get install -y -qq --no-install-recommends "${missing[@]}"
