#!/usr/bin/env bash
# The main job: set up (idempotent), then collect the random-fold dataset on the analytic env.
# Arguments go to the recipe, e.g. ./run.sh --preset=cpu  (./run.sh --help lists every setting).
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE} WANDB_MODE=${WANDB_MODE:-offline} WANDB_ERROR_REPORTING=false
exec .venv/bin/python recipes/collect.py "$@"
