#!/usr/bin/env bash
# One-shot, idempotent set-up of the MetaWorld benchmark environment in .venv-mw.
# MetaWorld 3.1.1 pins mujoco==3.3.0 while the main .venv runs mujoco 4.0, so the benchmark gets
# its own environment: the CPU torch build when there is no CUDA (as scripts/setup.sh does),
# then sgdapp itself (editable) with its `metaworld` and `dev` extras, the two pins as constraints.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
VENV=.venv-mw
MW_PINS=("mujoco==3.3.0" "metaworld==3.1.1")

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)

# Skip the rest when nothing changed since the last successful set-up.
stamp_src=$(cat pyproject.toml setup.py scripts/setup_metaworld.sh | sha256sum | cut -d' ' -f1)
if [ -f .setup-mw-stamp ] && [ "$(cat .setup-mw-stamp)" = "$stamp_src" ] \
   && "$VENV/bin/python" -c "import metaworld, sgdapp.app" 2>/dev/null; then
  exit 0
fi
"${PIP[@]}" install --upgrade pip >/dev/null

# torch: CPU build unless CUDA is present (then pip resolves it from pyproject's range).
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "[setup-mw] CUDA found: torch comes from your index"
  else
    echo "[setup-mw] no CUDA: installing the CPU build of torch"
    "${PIP[@]}" install "torch==${SGDAPP_CPU_TORCH:-2.13.0}"
  fi
fi

echo "[setup-mw] installing sgdapp[metaworld,dev] with ${MW_PINS[*]}"
constraints=$(mktemp)
trap 'rm -f "$constraints"' EXIT
printf '%s\n' "${MW_PINS[@]}" > "$constraints"
"${PIP[@]}" install -c "$constraints" "${MW_PINS[@]}" -e ".[metaworld,dev]"
echo "$stamp_src" > .setup-mw-stamp
