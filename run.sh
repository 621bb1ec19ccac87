#!/usr/bin/env bash
# The main job: set up (idempotent), then the whole experiment on the analytic env at 64 px:
# collect 300 random folds, train the scaled FCN-DQN, evaluate it with the baselines, write results.
# Arguments go to the recipe and override the preset, e.g. ./run.sh --train.steps=500
# (./run.sh --help lists every setting). Each stage resumes if interrupted.
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE} WANDB_MODE=${WANDB_MODE:-offline} WANDB_ERROR_REPORTING=false
exec .venv/bin/python recipes/dqn_scaled.py --preset=cpu "$@"
