"""Evaluate a trained checkpoint (any grid, any backend) under the protocol, with optional baselines.

    python recipes/evaluate.py --checkpoint=runs/dqn_scaled_ideal_64px/train/checkpoint.pt   # at the checkpoint's resolution
    python recipes/evaluate.py --checkpoint=pretrained/sapien_64px/scaled/checkpoint.pt --env.backend=sapien --eval.max_folds=4
    python recipes/evaluate.py --checkpoint=... --grid.rotations=16 --grid.scales=2,1.5,1,0.667,0.5
    python recipes/evaluate.py --checkpoint=... --eval.baselines=false --out=runs/eval16x5
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from foldrl.config import ConfigError, parse_config
from foldrl.pipeline import EvalConfig, baseline_policies, eval_env, evaluate_methods, write_report
from foldrl.policies import GreedyFoldPolicy
from foldrl.settings import EnvConfig, GridConfig
from foldrl.training import load_q


@dataclass
class EvaluateConfig:
    checkpoint: str = ""
    env: EnvConfig = field(default_factory=lambda: EnvConfig(resolution=0))  # resolution 0: the checkpoint's
    grid: GridConfig = field(default_factory=GridConfig)  # the grid to act on (test-time bins)
    centre_bias: float = 4.0  # of the random baseline
    eval: EvalConfig = field(default_factory=EvalConfig)
    out: str = "runs/evaluate"


def main(argv=None) -> int:
    try:
        cfg = parse_config(EvaluateConfig(), argv, prog="recipes/evaluate.py")
        if not cfg.checkpoint:
            raise ConfigError("--checkpoint=PATH is required")
        q = load_q(cfg.checkpoint).with_grid(cfg.grid.make())
        if cfg.env.resolution == 0:
            cfg.env.resolution = q.geometry.resolution
        if q.geometry.resolution != cfg.env.resolution:
            raise ConfigError(
                f"the checkpoint was trained at {q.geometry.resolution} px; set --env.resolution={q.geometry.resolution}"
            )
    except (ConfigError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        env = eval_env(cfg.env, cfg.eval)
        name = f"{'scaled' if q.scaled else 'noscale'} {cfg.grid.rotations}x{len(cfg.grid.scales)}"
        policies = {name: lambda goal: GreedyFoldPolicy(q)}
        if cfg.eval.baselines:
            policies |= baseline_policies(env, cfg.grid.make(), cfg.centre_bias, cfg.eval.seed)
        methods = evaluate_methods(env, policies, cfg.eval)
    except (ValueError, ConnectionError) as err:  # bad env settings; the hardware backend's server failing
        print(f"error: {err}", file=sys.stderr)
        return 3
    header = f"Checkpoint `{cfg.checkpoint}` on `{cfg.env.backend}` at {cfg.env.resolution} px, {cfg.eval.trials} trials per goal."
    print(header + "\n\n" + write_report(methods, Path(cfg.out), header))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
