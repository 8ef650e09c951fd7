#!/usr/bin/env bash
# The README's main-job command: set up .venv, then train one shared NerveNet policy on all five walkers
# with the small default config (wandb offline unless WANDB_MODE says otherwise). Extra arguments go to
# `mtnerve train`, e.g. `bash tools/train.sh --run-dir runs/mine --total-steps 200000`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup_env.sh
export WANDB_MODE="${WANDB_MODE:-offline}" MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/mtnerve train --config configs/default.yaml "$@"
