"""Report a fold dataset's health without changing it: size, fold statuses, data files, checksums.

    python recipes/check_dataset.py --dataset=datasets/random_sapien_64px_300

Exit 0 when every data file has its recorded size and every transition its checksum; exit 2, with
the damaged file or transitions named, otherwise.
"""

from __future__ import annotations

import time

from foldrl.cli import run_recipe
from foldrl.config import parse_config
from foldrl.data.dataset import FoldDataset
from foldrl.settings import CheckConfig


def main(argv=None) -> int:
    def body():
        cfg = parse_config(CheckConfig(), argv, prog="recipes/check_dataset.py")
        if not cfg.dataset:
            raise ValueError("--dataset=DIR is required")
        start = time.time()
        dataset = FoldDataset.open(cfg.dataset, damaged="skip")  # read-only; damage is reported below
        bad = dataset.damaged_transitions()
        seconds = time.time() - start
        env = dataset.metadata["settings"].get("env", {})
        print(f"dataset {dataset.path}: {len(dataset)} of {dataset.size} transitions "
              f"({env.get('backend', '?')}, {env.get('resolution', '?')} px), fold statuses {dataset.status_counts()}")
        print(f"data files: sizes as recorded; checksums: {len(dataset) - len(bad)} of {len(dataset)} match "
              f"(checked in {seconds:.2f} s)")
        if bad:
            raise ValueError(f"{len(bad)} damaged transitions: {bad}")

    return run_recipe(body)


if __name__ == "__main__":
    raise SystemExit(main())
