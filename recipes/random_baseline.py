"""The random data-collection policy (and the program oracle) under the evaluation protocol.

    python recipes/random_baseline.py --env.resolution=64
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from foldrl.cli import run_recipe
from foldrl.config import parse_config
from foldrl.pipeline import EvalConfig, baseline_policies, eval_env, evaluate_methods, write_report
from foldrl.settings import EnvConfig, GridConfig


@dataclass
class RandomBaselineConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    centre_bias: float = 4.0
    eval: EvalConfig = field(default_factory=EvalConfig)
    out: str = "runs/random_baseline"


def main(argv=None) -> int:
    def body():
        cfg = parse_config(RandomBaselineConfig(), argv, prog="recipes/random_baseline.py")
        env = eval_env(cfg.env, cfg.eval)
        policies = baseline_policies(env, cfg.grid.make(), cfg.centre_bias, cfg.eval.seed, oracle=cfg.eval.baselines)
        methods = evaluate_methods(env, policies, cfg.eval)
        header = f"Random policy on `{cfg.env.backend}` at {cfg.env.resolution} px, {cfg.eval.trials} trials per goal."
        print(header + "\n\n" + write_report(methods, Path(cfg.out), header))

    return run_recipe(body, kept="nothing is lost (an evaluation keeps no state)")


if __name__ == "__main__":
    raise SystemExit(main())
