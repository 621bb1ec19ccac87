"""Calibrate the success measure of a backend, and save the goal sheet.

    python recipes/calibrate_success.py                          # analytic env, 200 px, 20 trials per goal
    python recipes/calibrate_success.py --env.resolution=64 --trials=20
    python recipes/calibrate_success.py --write_docs=true        # also rewrite docs/success_calibration_<backend>_<res>px.md

Prints, per goal, how often the goal's own fold program succeeds from the standard (jittered flat)
start, the mismatch of the untouched start and of the other goals' programs, and how often the
random policy succeeds; and a recommended threshold. Also writes the goal picture sheet.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from envs.goals import GOALS, PAPER_GOALS, save_goal_sheet
from foldrl.cli import run_recipe
from foldrl.config import ConfigError, parse_config
from foldrl.evaluation.success_calibration import calibrate_success
from foldrl.settings import CalibrateConfig


def main(argv=None) -> int:
    return run_recipe(lambda: _calibrate(parse_config(CalibrateConfig(), argv, prog="recipes/calibrate_success.py")),
                      kept="nothing is kept (a calibration writes at its end)")


def _calibrate(cfg: CalibrateConfig) -> None:
    goals = {"all": list(GOALS), "paper": list(PAPER_GOALS)}.get(cfg.goals, [g for g in cfg.goals.split(",") if g])
    unknown = [g for g in goals if g not in GOALS]
    if unknown:
        raise ConfigError(f"unknown goals {unknown}; choose 'all', 'paper' or names from {sorted(GOALS)}")
    env = cfg.env.make(seed=cfg.seed)
    tag = f"{cfg.env.backend}_{cfg.env.resolution}px"
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    sheet = out / f"goals_{tag}.png"
    save_goal_sheet(env, sheet, goals)
    start = time.time()
    report = calibrate_success(
        env, trials=cfg.trials, random_folds=cfg.random_folds, seed=cfg.seed, progress=cfg.progress, goals=goals,
        random_trials=None if cfg.random_trials < 0 else cfg.random_trials,
    )
    seconds = time.time() - start
    text = report.markdown()
    print(text)
    print(f"({seconds:.0f} s)")
    (out / f"calibration_{tag}.json").write_text(json.dumps(report.as_dict(), indent=2))
    (out / f"calibration_{tag}.md").write_text(text + "\n")
    if cfg.write_docs:
        docs = Path("docs")
        shutil.copyfile(sheet, docs / f"goals_{tag}.png")
        (docs / f"success_calibration_{tag}.md").write_text(
            f"# Success-measure calibration: `{cfg.env.backend}` at {cfg.env.resolution} px\n\n"
            f"Command: `python recipes/calibrate_success.py --env.backend={cfg.env.backend} "
            f"--env.resolution={cfg.env.resolution} --trials={cfg.trials} --random_trials={cfg.random_trials} "
            f"--goals={cfg.goals} --write_docs=true` "
            f"({seconds:.0f} s on this machine).\n\n{text}\n"
        )


if __name__ == "__main__":
    raise SystemExit(main())
