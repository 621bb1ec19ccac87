"""Evaluate the policies a training run kept along the way: successes against training steps.

    python recipes/learning_curve.py --runs=runs/curve_sapien_64px/scaled,runs/curve_sapien_64px/noscale
    python recipes/learning_curve.py --runs=... --eval.trials=10 --out=runs/learning_curve_10
    python recipes/learning_curve.py --help                # every setting

The runs are training folders trained with ``--snapshots=500,1000,...`` (``recipes/train.py`` or any
recipe's ``--train.snapshots``). Each snapshot's evaluation is saved as it finishes: rerunning the same
command resumes, and evaluates only snapshots that are new. Writes ``curve.md``, ``curve.csv`` and
``curve.png`` under ``--out``.
"""

from __future__ import annotations

import os
from pathlib import Path

from foldrl.cli import run_recipe
from foldrl.config import parse_config
from foldrl.evaluation.learning_curve import CurveConfig, run_learning_curve

FIXED = {"eval.baselines": "the curve's baselines are --baselines (evaluated once, drawn as levels)"}


def main(argv=None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    def body():
        cfg = parse_config(CurveConfig(), argv, prog="recipes/learning_curve.py", fixed=FIXED)
        run_learning_curve(cfg)
        print((Path(cfg.out) / "curve.md").read_text())

    return run_recipe(body, kept="every finished snapshot's evaluation and every finished trial are saved")


if __name__ == "__main__":
    raise SystemExit(main())
