#!/usr/bin/env bash
# Installs catre and its development tools into the current Python environment.
# Idempotent: re-running it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# torch first, pinned to the CPU wheel, when no torch is present: a bare "torch"
# requirement would otherwise download a CUDA build of several GB.
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing torch==2.13.0 (CPU build)"
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
# --only-binary: wheels only, nothing is compiled (fpsample's newest release has no wheel for every
# Python; its older wheel gives the same samples). Should a dependency ever lack a wheel for this
# Python, say so and allow a source build rather than fail.
echo "setup: installing catre and its development tools (pip install -e '.[dev]', wheels only)"
if ! "$PY" -m pip install --quiet --only-binary=:all: -e ".[dev]"; then
  echo "setup: a dependency has no wheel for this Python; retrying with source builds allowed"
  "$PY" -m pip install --quiet --prefer-binary -e ".[dev]"
fi

# The ICP baseline's Open3D (CPU wheel) and the libusb it links against; optional: without
# them `catre refine --method icp` says how to install them and its tests skip.
if ! "$PY" -c "import open3d" >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && ! ldconfig -p | grep -q libusb-1.0; then
    echo "setup: installing Debian's libusb-1.0-0 (Open3D needs it)"
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 \
      || echo "setup: could not install libusb-1.0-0; the ICP baseline tests will skip"
  fi
  echo "setup: installing Open3D (the ICP baseline)"
  "$PY" -m pip install --quiet --prefer-binary "open3d-cpu>=0.18" || "$PY" -m pip install --quiet "open3d>=0.18" \
    || echo "setup: could not install Open3D; the ICP baseline tests will skip"
fi
command -v pyenv >/dev/null 2>&1 && pyenv rehash || true
echo "setup: done"
