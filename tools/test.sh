#!/usr/bin/env bash
# The README's test command: set up .venv and run the whole suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup_env.sh
export WANDB_MODE=disabled MUJOCO_GL=egl
exec .venv/bin/python -m pytest -q "$@"
