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
import sys

from foldrl.collection import collect
from foldrl.config import ConfigError, parse_config
from foldrl.dataset import DatasetSettingsError
from foldrl.settings import COLLECT_PRESETS, CollectConfig


def main(argv=None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        cfg = parse_config(CollectConfig(), argv, COLLECT_PRESETS, prog="recipes/collect.py")
        result = collect(cfg)
    except (ConfigError, DatasetSettingsError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ConnectionError as err:  # the hardware backend: the fold server went away or refused
        print(f"error: {err}", file=sys.stderr)
        print("every completed fold is saved; run the same command again to resume", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("\ninterrupted: every completed fold is saved; run the same command again to resume", file=sys.stderr)
        return 130
    rate = result.collected_now / result.seconds if result.seconds else float("nan")
    picture = result.path / "transitions.png"
    print(
        f"dataset {result.path}: {result.transitions} transitions ({result.collected_now} new in "
        f"{result.seconds:.1f} s, {rate:.1f} folds/s)" + (f"; picture: {picture}" if picture.exists() else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
