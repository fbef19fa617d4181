#!/usr/bin/env bash
# System packages: offscreen rendering and a faster malloc (idempotent; run as root or with sudo).
#  - MuJoCo (MetaWorld, Adroit) renders with EGL on Mesa: libegl1, libegl-mesa0, libgl1-mesa-dri.
#  - Open3D needs libusb-1.0-0 at import time.
#  - SAPIEN (ManiSkill) renders on the CPU only with Mesa lavapipe >= 24.3, which on
#    Debian 12 comes from bookworm-backports (Debian 12's own 22.3 fails with
#    "failed to find a rendering device").
#  - ffmpeg is used by imageio for MP4 rollout videos (imageio-ffmpeg ships one too).
#  - libtcmalloc-minimal4: training runs on tcmalloc, 2.3x faster a CPU step than on glibc's malloc (stamp_ms/cpu_allocator.py).
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

need=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libusb-1.0-0 libgomp1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
# Debian 13 and Ubuntu 24.04 call it libtcmalloc-minimal4t64
if ! dpkg -s libtcmalloc-minimal4 >/dev/null 2>&1 && ! dpkg -s libtcmalloc-minimal4t64 >/dev/null 2>&1; then
  if apt-cache show libtcmalloc-minimal4t64 >/dev/null 2>&1; then need+=(libtcmalloc-minimal4t64); else need+=(libtcmalloc-minimal4); fi
fi

lavapipe_ok() {
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3
}

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
updated=0
apt_update() { if [ $updated -eq 0 ]; then $SUDO apt-get update -qq; updated=1; fi; }

if [ ${#need[@]} -gt 0 ]; then
  apt_update
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

if ! lavapipe_ok; then
  if [ "$codename" = "bookworm" ]; then
    list=/etc/apt/sources.list.d/bookworm-backports.list
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee "$list" >/dev/null
      updated=0
    fi
    apt_update
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
      -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    apt_update
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1
  fi
  lavapipe_ok || echo "warning: mesa-vulkan-drivers < 24.3; SAPIEN/ManiSkill CPU rendering will not work" >&2
fi
echo "system packages ok: $(dpkg-query -W -f='mesa-vulkan-drivers ${Version}' mesa-vulkan-drivers)"
