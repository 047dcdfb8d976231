#!/usr/bin/env bash
# Install svflash and everything it needs on a fresh Debian/Ubuntu machine:
#   1. system GL libraries for headless pyrender (EGL and OSMesa) and pymeshlab,
#   2. torch (the CPU build 2.13.0 where this machine has it on disk, else PyTorch's CPU index),
#   3. svflash itself (editable, with the [dev] and [cluster] extras: tests, Ray and submitit launchers),
#      then PyOpenGL 3.1.10 for OSMesa
#      (pyrender pins 3.1.0, which cannot use OSMesa; installing it afterwards is safe).
# Usage: bash .ci/install.sh        (PYTHON=python3.11 to choose the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# blender + python3-numpy: the Blender import test of svflash export (tests/export, benchmarks/viewers.py)
packages="libgl1 libopengl0 libegl1 libegl-mesa0 libgbm1 libgl1-mesa-dri libosmesa6 chromium blender python3-numpy"
if command -v apt-get >/dev/null 2>&1; then
  missing=$(for p in $packages; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
  if [ -n "$missing" ]; then
    sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends $missing
  fi
else
  echo "warning: no apt-get; install libGL, libEGL and libOSMesa with your package manager" >&2
fi

if ! "$PYTHON" -c "import torch" >/dev/null 2>&1; then
  if ls /opt/wheels/torch-2.13.0* >/dev/null 2>&1; then  # the CPU build on this machine's disk
    "$PYTHON" -m pip install -q "torch==2.13.0"
  else
    "$PYTHON" -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
  fi
fi

"$PYTHON" -m pip install -q -e ".[dev,cluster]"
"$PYTHON" -m pip install -q "PyOpenGL==3.1.10" 2>&1 | grep -v "dependency conflicts\|pyrender 0.1.45 requires" || true
if command -v npm >/dev/null 2>&1; then   # svflash export's tests: glTF-Validator and three.js (.ci/node/package-lock.json)
  npm ci --prefix .ci/node --no-audit --no-fund --loglevel=error
else
  echo "warning: no npm; the glTF-Validator and three.js tests of svflash export will fail (apt-get install nodejs npm)" >&2
fi
"$PYTHON" - <<'PY'
import torch, pyrender, pymeshlab, pycolmap, OpenEXR, rawpy, kornia, hydra
print(f"svflash installed: torch {torch.__version__}, pycolmap {pycolmap.__version__}")
PY
