#!/usr/bin/env bash
# The test suite: set up (idempotent), then pytest. ./test.sh --slow adds the slow tests.
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE} WANDB_MODE=disabled WANDB_ERROR_REPORTING=false
args=()
slow=0
for a in "$@"; do
  if [ "$a" = "--slow" ]; then slow=1; else args+=("$a"); fi
done
if [ "$slow" = 1 ]; then marker=(); else marker=(-m "not slow"); fi
exec .venv/bin/python -m pytest "${marker[@]}" ${args[@]+"${args[@]}"}
