#!/usr/bin/env bash
# System set-up for the SimplerEnv suite (run as root; idempotent, quick when done).
# SAPIEN 3 renders only through Vulkan. Without a GPU that is Mesa's lavapipe, and bookworm's own
# Mesa 22 is too old for SAPIEN 3: take mesa-vulkan-drivers (Mesa 25) from bookworm-backports.
# The backports entry is derived from the machine's own Debian sources (same mirror, same keyring).
set -euo pipefail

want_major=25
have_lavapipe() {
    local v
    v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
    [ -n "$v" ] && [ "${v%%.*}" -ge "$want_major" ] 2>/dev/null && dpkg-query -W libvulkan1 >/dev/null 2>&1
}
if have_lavapipe; then
    echo "simpler: mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) already installed"
    exit 0
fi

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
if [ -z "$codename" ]; then echo "simpler: cannot read VERSION_CODENAME from /etc/os-release" >&2; exit 1; fi
backports="${codename}-backports"
list_dir=/etc/apt/sources.list.d

already_enabled() {
    grep -rqsE "^[^#]*\b${backports}\b" /etc/apt/sources.list "$list_dir"/*.list "$list_dir"/*.sources
}

if ! already_enabled; then
    out="$list_dir/vla-bench-${backports}.sources"
    # deb822 stanza whose Suites name the release itself (not -security): reuse its URIs and Signed-By.
    stanza=$(awk -v rel="$codename" '
        BEGIN { RS=""; FS="\n" }
        {
            suites=""; uris=""; comps=""; signed=""; types=""
            for (i = 1; i <= NF; i++) {
                if ($i ~ /^Suites:/)     suites=$i
                if ($i ~ /^URIs:/)       uris=$i
                if ($i ~ /^Components:/) comps=$i
                if ($i ~ /^Signed-By:/)  signed=$i
                if ($i ~ /^Types:/)      types=$i
            }
            n = split(suites, s, /[ \t]+/)
            for (j = 2; j <= n; j++) if (s[j] == rel && uris != "") {
                print "Types: deb"; print uris; print "Suites: " rel "-backports"
                print (comps != "" ? comps : "Components: main")
                if (signed != "") print signed
                exit
            }
        }' "$list_dir"/*.sources 2>/dev/null || true)
    if [ -z "$stanza" ]; then
        # one-line format: "deb [opts] URI <codename> components..."
        line=$(grep -hsE "^deb(\s+\[[^]]*\])?\s+\S+\s+${codename}\s" /etc/apt/sources.list "$list_dir"/*.list | head -n1 || true)
        if [ -z "$line" ]; then
            echo "simpler: no apt source for '$codename' found to derive $backports from; add it by hand" >&2
            exit 1
        fi
        out="$list_dir/vla-bench-${backports}.list"
        stanza=$(echo "$line" | sed -E "s/(\s)${codename}(\s)/\1${backports}\2/")
    fi
    echo "$stanza" > "$out"
    echo "simpler: wrote $out"
fi

# The caller serialises apt (e.g. `flock /tmp/apt.lock`); taking the lock here would deadlock it.
# Installed from backports together with the Mesa GL/EGL libraries it must match (same version).
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t "$backports" \
    mesa-vulkan-drivers libvulkan1 libgl1-mesa-dri libegl-mesa0 libglx-mesa0
echo "simpler: installed mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
