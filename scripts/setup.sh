#!/usr/bin/env bash
# One-shot, idempotent set-up: system libraries for offscreen rendering, a virtual environment
# in .venv, the CPU build of torch when there is no CUDA, then sgdapp itself with its dev tools.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3

have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }

# 1. Mesa for MuJoCo's offscreen renderer (EGL, with OSMesa as the fallback).
if ! have_lib libEGL.so.1 || ! have_lib libOSMesa.so; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "[setup] installing Mesa (EGL/OSMesa) for offscreen rendering"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null
  else
    echo "[setup] warning: libEGL/libOSMesa missing and apt-get not usable; install Mesa (libegl1 libosmesa6)" >&2
  fi
fi

# 2. The virtual environment.
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)

# Skip the rest when nothing changed since the last successful set-up.
stamp_src=$(cat pyproject.toml setup.py scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f .setup-stamp ] && [ "$(cat .setup-stamp)" = "$stamp_src" ] && .venv/bin/python -c "import sgdapp.app" 2>/dev/null; then
  exit 0
fi
"${PIP[@]}" install --upgrade pip >/dev/null

# 3. torch: on a machine without CUDA take the CPU build so no multi-GB CUDA wheel is pulled;
#    with CUDA, leave torch to the user's index (pip resolves it from pyproject's range).
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "[setup] CUDA found: torch comes from your index"
  else
    echo "[setup] no CUDA: installing the CPU build of torch"
    "${PIP[@]}" install "torch==${SGDAPP_CPU_TORCH:-2.13.0}"
  fi
fi

# 4. sgdapp, editable, with the test and lint tools, matplotlib (the benchmarks' plots, which the tests draw)
#    and Ray (paper_tables.py --ray, which a test runs on a local head: an 81 MB wheel and five small
#    packages, about 12 s from the local index, nothing else upgraded).
echo "[setup] installing sgdapp and its dependencies"
"${PIP[@]}" install -e ".[dev,bench,ray]"
echo "$stamp_src" > .setup-stamp
