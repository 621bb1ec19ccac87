"""Run a wandb sweep YAML locally, without a wandb server; resumable.

    python recipes/sweep.py --sweep=sweeps/methods.yaml --parallel=2           # -> runs/sweeps/methods/
    python recipes/sweep.py --sweep=sweeps/bins.yaml --extra=--preset=tiny     # extra args for every run
    python recipes/sweep.py --sweep=sweeps/x.yaml --run_cap=20                 # random/bayes sweeps
    python recipes/report_sweep.py --results=runs/sweeps/methods/results.jsonl # the table and plots

Every run is its own process (WANDB_MODE=offline: upload later with `wandb sync <run dir>/wandb/offline-run-*`),
recorded in <out>/results.jsonl as it ends. Interrupt or kill it and run the same command again:
finished runs are not run again. With a wandb account use wandb itself instead:
`wandb sweep sweeps/methods.yaml`, then `wandb agent <entity/project/sweep_id>` on each machine.
"""

from __future__ import annotations

import shlex
from pathlib import Path

from foldrl.cli import run_recipe
from foldrl.config import ConfigError, parse_config
from foldrl.experiments.sweep_runner import LocalSweep
from foldrl.settings import SweepConfig


def main(argv=None) -> int:
    def body():
        cfg = parse_config(SweepConfig(), argv, prog="recipes/sweep.py")
        if not cfg.sweep:
            raise ConfigError("--sweep=<sweeps/x.yaml> is required")
        if cfg.wandb_mode not in ("offline", "disabled"):
            raise ConfigError(f"wandb_mode must be offline or disabled here (online: use wandb agent), got {cfg.wandb_mode!r}")
        out = cfg.out or f"runs/sweeps/{Path(cfg.sweep).stem}"
        sweep = LocalSweep(cfg.sweep, out, parallel=cfg.parallel, run_cap=cfg.run_cap or None, extra_args=tuple(shlex.split(cfg.extra)),
                           retry_failed=cfg.retry_failed, wandb_mode=cfg.wandb_mode, progress=cfg.progress)
        records = sweep.run()
        states = [r["state"] for r in records.values()]
        print(f"sweep {out}: {states.count('finished')} finished, {states.count('failed')} failed; results {out}/results.jsonl")
        return 0 if "failed" not in states else 1

    return run_recipe(body, kept="finished runs are recorded")


if __name__ == "__main__":
    raise SystemExit(main())
