"""Train (or resume) the FCN-DQN offline on a collected dataset, nothing else.

    python recipes/train.py --dataset=data/random_sapien_64px --out=runs/train_scaled --steps=10000
    python recipes/train.py --dataset=... --method=noscale --out=runs/train_noscale
    python recipes/train.py --dataset=... --snapshots=500,1000,2000,5000,10000   # policies kept for a learning curve
    python recipes/train.py --help                # every setting

Rerunning the same command resumes from ``<out>/checkpoint.pt`` with exactly the losses of an
uninterrupted run; a larger ``--steps`` continues a finished run.
"""

from __future__ import annotations

import os

from foldrl.agent.training import TrainConfig, train
from foldrl.cli import run_recipe
from foldrl.config import parse_config


def main(argv=None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    def body():
        result = train(parse_config(TrainConfig(), argv, prog="recipes/train.py"))
        print(f"trained {result.steps} steps in {result.seconds:.0f} s this session (mean loss {result.final_loss:.4f}"
              f"{', early stop' if result.stopped_early else ''}); checkpoint {result.out / 'checkpoint.pt'}")

    return run_recipe(body)


if __name__ == "__main__":
    raise SystemExit(main())
