"""One method, one setting, its metrics: the program the sweeps in sweeps/*.yaml run.

    python recipes/experiment.py --method=scaled --preset=cpu
    python recipes/experiment.py --method=noscale --collect.grid.rotations=16 --test_grid.rotations=16
    python recipes/experiment.py --method=random --eval.goals=triangle,small_inward
    python recipes/experiment.py --help

Collects (or reuses) the dataset, trains (scaled / noscale) or not (random / oracle), evaluates,
writes ``out/metrics.json`` and logs ``success_rate`` (the sweeps' metric) to wandb (offline unless
WANDB_MODE says otherwise). Under ``wandb agent`` the sweep's values arrive as ``--key=value``.
"""

from __future__ import annotations

import os

from foldrl.cli import run_recipe
from foldrl.config import parse_config
from foldrl.experiments.experiment import EXPERIMENT_PRESET_HELP, EXPERIMENT_PRESETS, ExperimentConfig, run_experiment


def main(argv=None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return run_recipe(lambda: run_experiment(parse_config(ExperimentConfig(), argv, EXPERIMENT_PRESETS, prog="recipes/experiment.py",
                                                                 preset_help=EXPERIMENT_PRESET_HELP)))


if __name__ == "__main__":
    raise SystemExit(main())
