"""Evaluate trained checkpoints (any grid, any backend) under the protocol, beside the baselines.

    python recipes/evaluate.py --checkpoint=runs/dqn_scaled_ideal_64px/train/checkpoint.pt   # at the checkpoint's resolution
    python recipes/evaluate.py --checkpoint=... --grid.rotations=16 --grid.scales=2,1.5,1,0.667,0.5 --eval.baselines=
    # the model card's table (pretrained/README.md): every column, 10 trials per goal
    python recipes/evaluate.py --checkpoint=pretrained/sapien_64px/scaled_cql/snapshots/step_2000.pt \\
        --ablation_checkpoint=pretrained/sapien_64px/noscale_cql/snapshots/step_2000.pt --env.backend=sapien \\
        --eval.goals=paper --test_goals=edge_22deg,edge_19cm --eval.max_folds=4
    # an output ensemble: runs of one recipe with other training seeds, acting on the mean of their Q-maps
    python recipes/evaluate.py --checkpoint=runA/averaged_1000_2000.pt,runB/averaged_1000_2000.pt ...

The checkpoint's net acts on ``--grid`` (each unset setting: the net's training grid's) on ``--eval.goals``
(``paper``: the paper's six), beside the baselines. Several checkpoints (comma-separated) act as one
net on the mean of their Q-maps (``foldrl.agent.training.load_mean_q``). ``--ablation_checkpoint``
adds a second net (e.g. the no-scale ablation; several alike) on its own training grid.
``--test_goals`` are goals that need bins absent from training: the scaled net is evaluated there
on ``--grid`` and on the 16 x 5 test-time grid.
"""

from __future__ import annotations

from pathlib import Path

from foldrl.agent.action_grid import TEST_GRID
from foldrl.agent.training import load_mean_q
from foldrl.cli import run_recipe
from foldrl.config import ConfigError, check_output_folder, parse_config
from foldrl.evaluation.comparison import (
    baseline_policies,
    check_eval,
    eval_env,
    evaluate_methods,
    greedy_policy,
    write_report,
)
from foldrl.settings import EvalConfig, EvaluateConfig


def _name(q, grid) -> str:
    return (f"{'scaled' if q.scaled else 'noscale'} {grid.rotations}x{len(grid.scales)}"
            + (f" (mean of {q.net.size})" if q.net.size > 1 else ""))


def main(argv=None) -> int:
    def body():
        cfg = parse_config(EvaluateConfig(), argv, prog="recipes/evaluate.py")
        if not cfg.checkpoint:
            raise ConfigError("--checkpoint=PATH is required")
        check_eval(cfg.eval, cfg.env)
        check_output_folder(cfg.out)
        check_eval(EvalConfig(goals=cfg.test_goals))
        q = load_mean_q(list(cfg.checkpoint), cfg.compute, cfg.device)
        grid = cfg.grid.make_for(q.grid)
        q = q.with_grid(grid)
        nets = [(_name(q, grid), q)]
        if cfg.ablation_checkpoint:
            other = load_mean_q(list(cfg.ablation_checkpoint), cfg.compute, cfg.device)
            nets.append((_name(other, other.grid), other))
        if cfg.env.resolution == 0:
            cfg.env.resolution = q.geometry.resolution
        for path, net in zip([",".join(cfg.checkpoint), ",".join(cfg.ablation_checkpoint)], [n for _, n in nets]):
            if net.geometry.resolution != cfg.env.resolution:
                raise ConfigError(f"{path} was trained at {net.geometry.resolution} px; set --env.resolution={net.geometry.resolution}")
        if cfg.test_goals and not q.scaled:
            raise ConfigError("--test_goals needs a scaled checkpoint: the no-scale net acts only at its trained distances")
        env = eval_env(cfg.env, cfg.eval)
        policies = {name: greedy_policy(net) for name, net in nets}
        test_policies = {}
        if cfg.test_goals:
            fine = q.with_grid(TEST_GRID)
            test_policies = {nets[0][0]: policies[nets[0][0]], _name(fine, TEST_GRID): greedy_policy(fine)}
        if cfg.eval.baselines:
            policies |= baseline_policies(grid, cfg.centre_bias, cfg.eval.baselines)
        methods = evaluate_methods(env, policies, cfg.eval, journal_dir=Path(cfg.out) / "trials", env_cfg=cfg.env)
        if test_policies:
            extra = evaluate_methods(env, test_policies, EvalConfig(**{**vars(cfg.eval), "goals": cfg.test_goals}),
                                     journal_dir=Path(cfg.out) / "trials" / "test_goals", env_cfg=cfg.env)
            for name, res in extra.items():
                methods[name] = {**methods.get(name, {}), **res}
        header = (f"`{','.join(cfg.checkpoint)}`" + (f" and `{','.join(cfg.ablation_checkpoint)}`" if cfg.ablation_checkpoint else "")
                  + f" on `{cfg.env.backend}` at {cfg.env.resolution} px, {cfg.eval.trials} trials per goal, up to "
                  f"{cfg.eval.max_folds} folds, evaluation seed {cfg.eval.seed}.")
        print(header + "\n\n" + write_report(methods, Path(cfg.out), header))

    return run_recipe(body, kept="every finished trial is kept under <out>/trials")


if __name__ == "__main__":
    raise SystemExit(main())
