"""One method, one setting, its metrics: the program the sweeps in sweeps/*.yaml run.

    python recipes/experiment.py --method=scaled --preset=cpu
    python recipes/experiment.py --method=noscale --collect.grid.rotations=16 --test_grid.rotations=16
    python recipes/experiment.py --method=random --eval.goals=triangle,small_inward
    python recipes/experiment.py --method=scaled --fine_grid=true --ablation=true --eval.baselines=random,grid_oracle
    python recipes/experiment.py --help

Collects (or reuses) the dataset, trains (scaled / noscale) or not (random / oracle / grid_oracle),
evaluates the method alone unless told to add others, writes ``out/results.md`` and
``out/metrics.json`` and logs ``success_rate`` (the sweeps' metric) to wandb (offline unless
WANDB_MODE says otherwise). Under ``wandb agent`` the sweep's values arrive as ``--key=value``.
``recipes/dqn_scaled.py`` is this with the paper's comparison as its defaults.
"""

from __future__ import annotations

import os

from foldrl.experiments.experiment import experiment_main

if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    raise SystemExit(experiment_main())
