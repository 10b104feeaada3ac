#!/usr/bin/env bash
# The README's test command: set up, lint, then the whole test suite.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q "$@"
