"""End to end on the analytic env: random data -> offline training -> the evaluation protocol.

The scaled policy must beat the random data-collection policy on the paper's single-fold goals by a
clear margin. The numbers are measured and printed, not fixed: the assertion is the margin.
"""

import os

from foldrl.config import apply_overrides, parse_config
from foldrl.experiments.experiment import run_experiment
from foldrl.settings import COMPARISON, PRESETS, ExperimentConfig

os.environ["WANDB_MODE"] = "disabled"

SINGLE_FOLD_GOALS = ("small_inward", "triangle")


def test_scaled_policy_beats_random_on_single_fold_goals(tmp_path):
    cfg = parse_config(
        apply_overrides(ExperimentConfig(), {"method": "scaled", **COMPARISON}),
        [
            "--preset=cpu",
            f"--out={tmp_path / 'run'}",
            f"--collect.out={tmp_path / 'data'}",
            "--collect.size=300",
            "--train.steps=600",
            "--train.early_stop_loss=0",  # a fixed budget: the measured margin, not the stopping rule, is under test
            "--eval.trials=10",
            f"--eval.goals={','.join(SINGLE_FOLD_GOALS)}",
            "--fine_grid=false",
            "--ablation=false",
            "--collect.progress=false",
            "--train.progress=false",
            "--eval.progress=false",
        ],
        PRESETS,
    )
    summary = run_experiment(cfg)
    results = summary["results"]
    scaled = sum(results["scaled"][g] for g in SINGLE_FOLD_GOALS)
    random = sum(results["random"][g] for g in SINGLE_FOLD_GOALS)
    oracle = sum(results["oracle"][g] for g in SINGLE_FOLD_GOALS)
    print(f"\nsingle-fold goals, successes of {10 * len(SINGLE_FOLD_GOALS)}: scaled {scaled}, random {random}, oracle {oracle}")
    print((tmp_path / "run" / "results.md").read_text())
    assert oracle >= 18
    assert scaled >= random + 5, (scaled, random)
