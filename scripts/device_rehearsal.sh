#!/usr/bin/env bash
# The device check rehearsed on this CPU (issue #27), before any device time is spent: a fresh venv that holds only
# the lent machine's packages (scripts/device_image_packages.txt, numpy 2 included) plus the kit's wheels, built
# for this Python, then the whole bench/gpu_check.sh with --rehearsal (CPU, physx_cpu, small sizes). It proves the
# kit's import closure and the script; it measures nothing of the GPU.
#   bash scripts/device_rehearsal.sh        # after `make setup`; builds the kit first where .kit/ has none
# Output: runs/device-rehearsal/out/summary.md (the check's own table, on this CPU) and the sections' logs.
set -euo pipefail
cd "$(dirname "$0")/.."
R=${REHEARSAL_DIR:-runs/device-rehearsal}
PY=.venv/bin/python
[ -x "$PY" ] || { echo "device_rehearsal: run \`make setup\` first (the kit is built with .venv)"; exit 1; }
[ -f .kit/kit.tar.xz ] || "$PY" scripts/device_kit.py
# the kit again, for this machine's Python: the same pinned wheels and slimming rules, the lent machine's gl/ and data/
here=$("$PY" -c 'import sys; print(f"{sys.version_info.major}.{sys.version_info.minor}")')
mkdir -p "$R/build"
rm -rf "$R/build/gl" "$R/build/data" && cp -r runs/device-kit/gl runs/device-kit/data "$R/build/"
"$PY" scripts/device_kit.py --python-version "$here" --build "$R/build" --kit "$R/kit" --wheels-only --no-verify
# the image's packages in a venv of their own (made again when the list changes), and this machine's torch
stamp=$(sha256sum scripts/device_image_packages.txt | cut -c1-16)
if [ "$(cat "$R/venv/.image-list" 2>/dev/null)" != "$stamp" ]; then
  rm -rf "$R/venv" && python3 -m venv "$R/venv"
  "$R/venv/bin/pip" install -q --upgrade pip
  "$R/venv/bin/pip" install -q -r scripts/device_image_packages.txt
  site=$("$R/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  main=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  for d in torch torchgen functorch triton nvidia cuda "$main"/torch-*.dist-info "$main"/triton-*.dist-info; do
    ln -s "$main/$(basename "$d")" "$site/$(basename "$d")"
  done
  echo "$stamp" >"$R/venv/.image-list"
fi
rm -rf "$R/out"
PYTHON="$R/venv/bin/python" KIT="$R/kit/kit.tar.xz" OUT="$R/out" GPU_CHECK_WORK="$R/work" bash bench/gpu_check.sh --rehearsal
