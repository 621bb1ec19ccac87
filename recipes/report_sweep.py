"""Tables and plots of a sweep: the goals x methods table (Markdown + CSV), success rate against the
bin resolutions, IoU over folds per method. Failed and missing runs are shown as such.

    python recipes/report_sweep.py --results=runs/sweeps/methods/results.jsonl      # offline runner
    python recipes/report_sweep.py --wandb=<entity/project/sweep_id> --out=runs/report # a wandb sweep
    python recipes/report_sweep.py --results=... --paper=true   # with the paper's Table 1 beside it
"""

from __future__ import annotations

from pathlib import Path

from foldrl.cli import run_recipe
from foldrl.config import ConfigError, parse_config
from foldrl.experiments.sweep_report import load_wandb_sweep, write_sweep_report
from foldrl.experiments.sweep_runner import expected_grid, load_sweep, read_results
from foldrl.settings import ReportConfig


def main(argv=None) -> int:
    def body():
        cfg = parse_config(ReportConfig(), argv, prog="recipes/report_sweep.py")
        if bool(cfg.results) == bool(cfg.wandb):
            raise ConfigError("give one of --results=<results.jsonl> or --wandb=<entity/project/sweep_id>")
        if cfg.results:
            results = Path(cfg.results)
            if not results.exists():
                raise ConfigError(f"no results file {results}")
            records = list(read_results(results).values())
            sweep_file = Path(cfg.sweep) if cfg.sweep else results.parent / "sweep.yaml"
            out = Path(cfg.out) if cfg.out else results.parent
        else:
            if not cfg.out:
                raise ConfigError("--out=<folder> is required with --wandb")
            records = load_wandb_sweep(cfg.wandb)
            sweep_file = Path(cfg.sweep) if cfg.sweep else None
            out = Path(cfg.out)
        expected = []
        if sweep_file is not None and sweep_file.exists():
            config = load_sweep(sweep_file)
            if config["method"] == "grid":
                expected = expected_grid(config)
        text = write_sweep_report(records, out, expected=expected, title=cfg.title, paper=cfg.paper)
        print(text + f"\nwrote {out}/table.md, table.csv and the plots")

    return run_recipe(body, kept="nothing is lost (a report only reads)")


if __name__ == "__main__":
    raise SystemExit(main())
