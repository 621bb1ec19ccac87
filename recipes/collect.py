"""Collect random folds into an on-disk dataset (resumable).

    python recipes/collect.py                       # paper settings on the analytic env: 300 folds at 200 px
    python recipes/collect.py --preset=cpu          # 64 px
    python recipes/collect.py --env.backend=ideal --size=300 --out=data/mine --workers=2
    python recipes/collect.py --help                # every setting

Rerunning the same command resumes an interrupted collection; other settings on an existing
dataset are refused.
"""

from __future__ import annotations

import os

from foldrl.cli import run_recipe
from foldrl.config import parse_config
from foldrl.data.collection import collect
from foldrl.settings import COLLECT_PRESET_HELP, COLLECT_PRESETS, CollectConfig


def main(argv=None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    def body():
        result = collect(parse_config(CollectConfig(), argv, COLLECT_PRESETS, prog="recipes/collect.py",
                                      preset_help=COLLECT_PRESET_HELP))
        rate = result.collected_now / result.seconds if result.seconds else float("nan")
        picture = result.path / "transitions.png"
        print(
            f"dataset {result.path}: {result.transitions} transitions ({result.collected_now} new in "
            f"{result.seconds:.1f} s, {rate:.1f} folds/s)" + (f"; picture: {picture}" if picture.exists() else "")
        )

    return run_recipe(body, kept="every completed fold is saved")


if __name__ == "__main__":
    raise SystemExit(main())
