"""The experiment runner: collect (or resume) the random dataset, train (or resume), evaluate, report.

``run_experiment(cfg)`` is the one way to run an experiment; ``recipes/experiment.py`` (the sweeps'
program: one method alone) and ``recipes/dqn_scaled.py`` / ``dqn_noscale.py`` (the paper's comparison,
:data:`foldrl.settings.COMPARISON`) are its command lines.

1. collects (or reuses, or resumes) the random dataset ``collect.out``. Its grid is the training
   grid, as in the paper: the random policy folds in the training bins. Parallel runs that share a
   dataset wait for each other on a file lock.
2. trains ``method`` on it (``scaled`` / ``noscale``; resumable checkpoint under ``out/train``), or
   nothing for the baselines (``random``, the data-collection policy; ``oracle``, the goal's program;
   ``grid_oracle``, that program snapped to the evaluated grid). With ``ablation`` the other learned
   method is trained on the same dataset too (``out/train_<other>``).
3. evaluates under the protocol (:mod:`foldrl.evaluation.protocol`), every method on the same goal
   images: ``method`` on ``test_grid`` (``rotations=0``: the training grid; the no-scale net acts on
   its trained distances only), with ``fine_grid`` a scaled net also on the 16 x 5 test-time grid
   (row ``<method> 16x5``), the ablation on its training grid, and the ``eval.baselines``. Finished
   trials are kept under ``out/trials`` as they end, so a rerun continues.
4. writes ``results.md`` / ``.csv`` (goals x methods), ``iou_curves.png``, for a learned method
   ``rollout_<goal>.gif`` and ``heatmap_<goal>.png``, ``config.json`` (every setting) and
   ``metrics.json``, and logs the metrics to the run's TorchRL logger (``train.logger``: wandb by default).

The metrics (of ``method``): ``success_rate``, the mean over goals of successes / trials (the sweeps'
metric); ``success/<goal>``; ``iou_curve``, the mean IoU after k folds; ``train_steps``.
``metrics.json`` also holds every evaluated method's successes per goal (``results``).

Under a wandb sweep agent the settings also come from ``wandb.config``. wandb runs offline unless
``WANDB_MODE`` says otherwise; offline runs can be uploaded later with ``wandb sync``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from envs import ResetMode, reset_request
from envs.pictures import upscale
from foldrl.agent.action_grid import TEST_GRID
from foldrl.agent.policies import GreedyFoldPolicy
from foldrl.agent.training import METHODS as LEARNED_METHODS
from foldrl.agent.training import TrainConfig, check_train_config, load_q, train
from foldrl.config import apply_overrides, check_output_folder, config_to_dict, flat_config
from foldrl.data.collection import collect
from foldrl.evaluation.comparison import (
    BASELINES,
    baseline_policies,
    check_eval,
    eval_env,
    evaluate_methods,
    greedy_policy,
    write_report,
)
from foldrl.evaluation.protocol import pad_iou_curves
from foldrl.evaluation.reporting import save_heatmap_figure, save_rollout_gif
from foldrl.run_logger import check_logger, make_logger, wandb_run
from foldrl.settings import EXPERIMENT_FIXED, PRESET_HELP, PRESETS, ExperimentConfig

__all__ = ["ExperimentConfig", "METHODS", "default_out", "experiment_main", "run_experiment"]

METHODS = (*LEARNED_METHODS, *BASELINES)  # the learned methods (foldrl.agent.training), then the baselines


def _sweep_overrides(run, cfg) -> ExperimentConfig:
    """Values a wandb sweep put into ``wandb.config`` that name settings of ``cfg`` (they win)."""
    if run is None:  # another logger: no sweep settings
        return cfg
    known = flat_config(cfg)
    given = {k: v for k, v in dict(run.config).items() if k in known and v != known[k]}
    if not given:
        return cfg
    return apply_overrides(cfg, {k: ",".join(map(str, v)) if isinstance(v, (list, tuple)) else v for k, v in given.items()})


def default_out(cfg: ExperimentConfig) -> str:
    g = cfg.collect.grid
    return f"runs/{cfg.method}_{cfg.collect.env.backend}_{cfg.collect.env.resolution}px_{g.rotations}x{len(g.scales)}"


def _train_config(cfg: ExperimentConfig, method: str, dataset: str, out: Path) -> TrainConfig:
    return TrainConfig(**{**config_to_dict(cfg.train), "method": method, "dataset": dataset, "out": str(out)})


def check_experiment(cfg: ExperimentConfig, out: Path) -> None:
    """Refuse every setting that can be checked without work, before any file is written."""
    if cfg.method not in METHODS:
        raise ValueError(f"--method: unknown method {cfg.method!r}; choose from {list(METHODS)}")
    check_eval(cfg.eval, cfg.collect.env)
    check_output_folder(out)
    check_logger(cfg.train.logger)
    if cfg.method in LEARNED_METHODS:
        check_train_config(_train_config(cfg, cfg.method, cfg.train.dataset, out / "train"))
    cfg.collect.env.check()
    cfg.collect.grid.make()
    if cfg.test_grid.rotations:
        cfg.test_grid.make()


def _header(cfg, data, trained: dict, train_grid, test_grid) -> str:
    ran = "; ".join(f"{name} trained {r.steps} steps (mean loss {r.final_loss:.4f}{', early stop' if r.stopped_early else ''})"
                    for name, r in trained.items())
    return (f"`{cfg.method}` on `{cfg.collect.env.backend}` at {cfg.collect.env.resolution} px; dataset {data.transitions} "
            f"random folds ({data.path}{'; found complete, nothing collected' if data.collected_now == 0 else ''})"
            + (f"; {ran}" if ran else "")
            + f"; train grid {train_grid.rotations}x{len(train_grid.scales)}, test grid {test_grid.rotations}x{len(test_grid.scales)}; "
            f"{cfg.eval.trials} trials per goal, up to {cfg.eval.max_folds} folds, from flat starts with small random "
            "rotation/offset.")


def _pictures(env, q, results: dict, out: Path) -> None:
    """A rollout GIF and the Q heatmap of the first greedy fold on the flat start, per goal."""
    for goal, ev in results.items():
        if ev.frames:
            save_rollout_gif(ev.frames[0], upscale(ev.goal_pixels), out / f"rollout_{goal}.gif")
        td = GreedyFoldPolicy(q, keep_heatmaps=True)(env.reset(reset_request(ResetMode.FLAT, ev.goal_pixels)))
        save_heatmap_figure(out / f"heatmap_{goal}.png", td["pixels"].numpy(), td["q_heatmap"].numpy(), ev.goal_pixels,
                            td["action"].tolist())


def run_experiment(cfg: ExperimentConfig) -> dict:
    """Run ``cfg`` (module docstring); returns what ``metrics.json`` holds."""
    start = time.time()
    out = Path(cfg.out or default_out(cfg))
    check_experiment(cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    logger = make_logger(cfg.train.logger, out, f"{cfg.method}_{out.name}", cfg.train.wandb_project, flat_config(cfg))
    run = wandb_run(logger) if logger is not None else None
    try:
        cfg = _sweep_overrides(run, cfg)
        if not cfg.out and Path(default_out(cfg)) != out:  # the sweep changed the settings the folder is named by
            out = Path(default_out(cfg))
            check_experiment(cfg, out)
            out.mkdir(parents=True, exist_ok=True)
        dataset = str(Path(cfg.collect.output_dir()))  # where collect() puts it
        if cfg.method in LEARNED_METHODS:  # what the run trains, so that config.json records it
            cfg = dataclasses.replace(cfg, train=_train_config(cfg, cfg.method, dataset, out / "train"))
        if run is not None:
            run.config.update(flat_config(cfg), allow_val_change=True)
        (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
        data = collect(cfg.collect)
        train_grid = cfg.collect.grid.make()
        test_grid = cfg.test_grid.make() if cfg.test_grid.rotations else train_grid
        env = eval_env(cfg.collect.env, cfg.eval)
        trained, policies, q = {}, {}, None
        if cfg.method in LEARNED_METHODS:
            trained[cfg.method] = train(cfg.train, logger=logger)
            q = load_q(out / "train" / "checkpoint.pt", device=cfg.train.device)
            policies[cfg.method] = greedy_policy(q if test_grid.as_dict() == train_grid.as_dict() else q.with_grid(test_grid))
            if q.scaled and cfg.fine_grid and test_grid.as_dict() != TEST_GRID.as_dict():
                policies[f"{cfg.method} 16x5"] = greedy_policy(q.with_grid(TEST_GRID))
            if cfg.ablation:
                other = next(m for m in LEARNED_METHODS if m != cfg.method)
                trained[other] = train(_train_config(cfg, other, dataset, out / f"train_{other}"))  # its own logger
                policies[other] = greedy_policy(load_q(out / f"train_{other}" / "checkpoint.pt", device=cfg.train.device))
        # the random policy folds in the training bins; the grid oracle in the evaluated grid's
        names = [cfg.method] if cfg.method in BASELINES else []
        names += [b for b in cfg.eval.baselines if b not in names]
        for name in BASELINES:
            if name in names:
                grid = test_grid if name == "grid_oracle" else train_grid
                policies |= baseline_policies(grid, cfg.collect.centre_bias, (name,))
        methods = evaluate_methods(env, policies, cfg.eval, journal_dir=out / "trials", env_cfg=cfg.collect.env)
        header = _header(cfg, data, trained, train_grid, test_grid)
        table = write_report(methods, out, header)
        if q is not None:
            _pictures(env, q, methods[cfg.method], out)
        env.close()

        res = methods[cfg.method]
        trials = cfg.eval.trials
        longest = max(len(t) for ev in res.values() for t in ev.iou)
        padded = {g: pad_iou_curves(ev.iou, longest) for g, ev in res.items()}
        steps = trained[cfg.method].steps if cfg.method in trained else 0
        metrics = {
            "success_rate": float(np.mean([ev.success_count / trials for ev in res.values()])),
            **{f"success/{g}": ev.success_count for g, ev in res.items()},
            "trials": trials,
            "iou_curve": [float(v) for v in np.concatenate(list(padded.values())).mean(axis=0)],
            "iou_curves": {g: [float(v) for v in np.mean(ts, axis=0)] for g, ts in padded.items()},
            "train_steps": steps,
            "seconds": time.time() - start,
        }
        if logger is not None:
            logger.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))}, step=steps)
        if run is not None:
            run.summary.update({k: v for k, v in metrics.items() if k != "iou_curves"})
        summary = {"config": flat_config(cfg), "metrics": metrics, "dataset": str(data.path),
                   "results": {m: {g: ev.success_count for g, ev in r.items()} for m, r in methods.items()}}
        (out / "metrics.json").write_text(json.dumps(summary, indent=2))
        print(header + "\n\n" + table + f"\n\nsuccess_rate {metrics['success_rate']:.3f} ({cfg.method}); "
              f"wrote {out} in {metrics['seconds']:.0f} s")
        return summary
    finally:
        if logger is not None:
            logger.close()


def experiment_main(argv=None, prog: str = "recipes/experiment.py", defaults: dict | None = None) -> int:
    """Command-line entry of the experiment recipes: ``defaults`` over :class:`ExperimentConfig`,
    then a ``--preset``, then the ``--key=value`` settings; clear errors and exit codes."""
    from foldrl.cli import run_recipe
    from foldrl.config import parse_config

    def body():
        base = apply_overrides(ExperimentConfig(), defaults or {})
        cfg = parse_config(base, argv, PRESETS, prog=prog, preset_help=PRESET_HELP, fixed=EXPERIMENT_FIXED)
        if cfg.collect.env.resolution >= 200 and cfg.train.steps >= 20000 and cfg.method in LEARNED_METHODS:
            print(f"note: the paper's scale ({cfg.collect.env.resolution} px, {cfg.train.steps} steps) trains for ~8 h on "
                  "a 2-core CPU with bf16; --preset=cpu takes ~20 min, --preset=tiny ~30 s (--help lists the presets)", file=sys.stderr)
        run_experiment(cfg)

    return run_recipe(body)

