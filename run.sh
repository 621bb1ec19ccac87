#!/usr/bin/env bash
# The main job: set up (idempotent), then the whole experiment on the physical SAPIEN + Newton backend at 64 px:
# train the scaled FCN-DQN on the committed 300 random robot folds (complete, so none is collected), evaluate
# it with the baselines, write results (sized for a 2-core CPU: the preset "sapien"; --preset=cpu is the
# fuller comparison on the analytic env).
# Arguments go to the recipe and override the preset, e.g. ./run.sh --train.steps=1000; a --preset=NAME
# among them replaces "sapien" (./run.sh --preset=cpu, --preset=paper). ./run.sh --help lists every
# setting. Each stage resumes if interrupted.
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE} WANDB_MODE=${WANDB_MODE:-offline} WANDB_ERROR_REPORTING=false
preset=(--preset=sapien)
for a in "$@"; do
  case "$a" in --preset|--preset=*) preset=() ;; esac
done
exec .venv/bin/python recipes/dqn_scaled.py "${preset[@]}" "$@"
