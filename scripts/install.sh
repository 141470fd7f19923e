#!/usr/bin/env bash
# Install everything radarlabel needs from nothing: Debian packages, the venv, the pip packages.
# Idempotent: each step checks before it acts, so a second run takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES=(libusb-1.0-0 libgl1 libgomp1 chromium fonts-dejavu-core postgresql)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "install: Debian packages missing: ${missing[*]}" >&2
  if [ "$(id -u)" -ne 0 ]; then
    echo "install: need root to apt-get install ${missing[*]}" >&2
    exit 1
  fi
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q >&2
  apt-get install -y -q --no-install-recommends "${missing[@]}" >&2
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# torch first and alone, pinned, so pip takes the CPU wheel on disk and never a CUDA build.
.venv/bin/python -m pip install -q --disable-pip-version-check "torch==2.13.0"
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
.venv/bin/python -c "import open3d, torch, viser, rerun, cv2, shapely, sqlalchemy" \
  || { echo "install: an installed package failed to import" >&2; exit 1; }
# numba compiles the MUSIC kernels on first use (tens of seconds) and caches them beside the source:
# do it here, once, rather than in the first `build` or test that runs MUSIC.
.venv/bin/python -m radar.warm_up
echo "install: ok (.venv)" >&2
