"""The baselines under the evaluation protocol: the random data-collection policy, the program oracle
and the grid oracle (each goal's program snapped to ``grid``, the bins a learned policy acts in).

    python recipes/random_baseline.py --env.resolution=64
    python recipes/random_baseline.py --env.backend=sapien --env.resolution=64 --eval.baselines=grid_oracle --eval.max_folds=4
"""

from __future__ import annotations

from pathlib import Path

from foldrl.cli import run_recipe
from foldrl.config import ConfigError, check_output_folder, parse_config
from foldrl.evaluation.comparison import (
    BASELINES,
    baseline_policies,
    check_eval,
    eval_env,
    evaluate_methods,
    write_report,
)
from foldrl.settings import RandomBaselineConfig


def main(argv=None) -> int:
    def body():
        cfg = parse_config(RandomBaselineConfig(), argv, prog="recipes/random_baseline.py")
        if not cfg.eval.baselines:
            raise ConfigError(f"--eval.baselines is empty: choose one or more of {','.join(BASELINES)}")
        check_eval(cfg.eval, cfg.env)
        check_output_folder(cfg.out)
        env = eval_env(cfg.env, cfg.eval)
        policies = baseline_policies(cfg.grid.make(), cfg.centre_bias, cfg.eval.baselines)
        methods = evaluate_methods(env, policies, cfg.eval, journal_dir=Path(cfg.out) / "trials", env_cfg=cfg.env)
        header = (f"Baselines ({', '.join(cfg.eval.baselines)}) on `{cfg.env.backend}` at {cfg.env.resolution} px, grid "
                  f"{cfg.grid.rotations}x{len(cfg.grid.scales)}, {cfg.eval.trials} trials per goal, up to {cfg.eval.max_folds} folds.")
        print(header + "\n\n" + write_report(methods, Path(cfg.out), header))

    return run_recipe(body, kept="every finished trial is kept under <out>/trials")


if __name__ == "__main__":
    raise SystemExit(main())
