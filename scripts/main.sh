#!/usr/bin/env bash
# The README's main job: set up, then run the end-to-end pipeline on the MuJoCo stand-in.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/sgdapp demo "$@"
