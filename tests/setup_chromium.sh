#!/usr/bin/env bash
# Headless Chromium for the HTML report's browser test (tests/test_report_html.py). Debian's package:
# no browser download of its own. Idempotent: quick when installed. Run as root.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
    echo "chromium: already installed ($(chromium --version 2>/dev/null || echo '?'))"
    exit 0
fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "chromium: not installed and cannot apt-get here; the browser test will be skipped" >&2
    exit 0
fi
echo "chromium: installing"
export DEBIAN_FRONTEND=noninteractive
run() { if command -v flock >/dev/null; then flock /tmp/apt.lock "$@"; else "$@"; fi; }
run apt-get update -qq
run apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core \
    || echo "chromium: apt-get install failed; the browser test will be skipped" >&2
