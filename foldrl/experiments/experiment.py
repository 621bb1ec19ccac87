"""One experiment = one method, one setting, one set of metrics: the unit that sweeps vary.

``run_experiment(cfg)``:
1. collects (or reuses, or resumes) the random dataset ``collect.out``. Its grid is the training
   grid, as in the paper: the random policy folds in the training bins. Parallel runs that share a
   dataset wait for each other on a file lock.
2. trains ``method`` on it (``scaled`` / ``noscale``; resumable checkpoint under ``out/train``), or
   nothing for the baselines (``random``, the data-collection policy; ``oracle``, the goal's program;
   ``grid_oracle``, that program snapped to the evaluation grid).
3. evaluates it under the protocol on the test-time grid ``test_grid``. ``rotations=0`` means the
   training grid. The no-scale ablation is evaluated on its trained distances only.
4. writes ``out/metrics.json``, ``results.md`` / ``.csv`` and ``iou_curves.png``, and logs the
   metrics to the run's TorchRL logger (``train.logger``: wandb by default).

The metrics:
- ``success_rate``: the mean over goals of successes / trials (the sweeps' metric);
- ``success/<goal>``;
- ``iou_curve``: the mean IoU after k folds;
- ``train_steps``.

Settings come from the command line (``--key=value``, as ``wandb agent`` passes ``${args}``) and,
under a wandb sweep agent, from ``wandb.config`` too. wandb runs offline unless ``WANDB_MODE`` says
otherwise; offline runs can be uploaded later with ``wandb sync``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from foldrl.agent.training import METHODS as LEARNED_METHODS
from foldrl.agent.training import TrainConfig, load_q, train
from foldrl.config import apply_overrides, check_output_folder, config_to_dict, flat_config
from foldrl.data.collection import collect
from foldrl.evaluation.protocol import pad_iou_curves
from foldrl.experiments.pipeline import (
    BASELINES,
    baseline_policies,
    eval_env,
    evaluate_methods,
    greedy_policy,
    write_report,
)
from foldrl.run_logger import check_logger, make_logger, wandb_run
from foldrl.settings import PRESET_HELP, PRESETS, ExperimentConfig

__all__ = ["ExperimentConfig", "run_experiment", "METHODS", "flat_config", "EXPERIMENT_PRESETS", "EXPERIMENT_PRESET_HELP"]

METHODS = (*LEARNED_METHODS, *BASELINES)  # the learned methods (foldrl.agent.training), then the baselines


EXPERIMENT_PRESETS, EXPERIMENT_PRESET_HELP = PRESETS, PRESET_HELP  # the one preset table (foldrl.settings)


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
    return f"runs/experiments/{cfg.method}_{cfg.collect.env.backend}_{cfg.collect.env.resolution}px_{g.rotations}x{len(g.scales)}"


def run_experiment(cfg: ExperimentConfig) -> dict:
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; choose from {METHODS}")
    start = time.time()
    out = Path(cfg.out or default_out(cfg))
    check_output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    check_logger(cfg.train.logger)
    logger = make_logger(cfg.train.logger, out, f"{cfg.method}_{out.name}", cfg.train.wandb_project, flat_config(cfg))
    run = wandb_run(logger) if logger is not None else None
    try:
        cfg = _sweep_overrides(run, cfg)
        if not cfg.out and Path(default_out(cfg)) != out:  # the sweep changed the settings the folder is named by
            out = Path(default_out(cfg))
            out.mkdir(parents=True, exist_ok=True)
        if run is not None:
            run.config.update(flat_config(cfg), allow_val_change=True)
        (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
        data = collect(cfg.collect)
        train_grid = cfg.collect.grid.make()
        test_grid = cfg.test_grid.make() if cfg.test_grid.rotations else train_grid
        env = eval_env(cfg.collect.env, cfg.eval)
        steps = 0
        if cfg.method in ("scaled", "noscale"):
            train_cfg = TrainConfig(**{**config_to_dict(cfg.train), "method": cfg.method, "dataset": str(data.path),
                                       "out": str(out / "train")})
            result = train(train_cfg, logger=logger)
            steps = result.steps
            q = load_q(out / "train" / "checkpoint.pt", compute=cfg.train.compute)
            if test_grid.as_dict() != train_grid.as_dict():
                q = q.with_grid(test_grid)  # the no-scale ablation refuses distances it was not trained on
            policies = {cfg.method: greedy_policy(q)}
        else:
            # the random policy folds in the training bins; the grid oracle in the evaluated grid's
            grid = test_grid if cfg.method == "grid_oracle" else train_grid
            policies = baseline_policies(env, grid, cfg.collect.centre_bias, cfg.eval.seed, (cfg.method,))
        methods = evaluate_methods(env, policies, cfg.eval, journal_dir=out / "trials")
        env.close()
        header = (f"`{cfg.method}` on `{cfg.collect.env.backend}` at {cfg.collect.env.resolution} px; train grid "
                  f"{train_grid.rotations}x{len(train_grid.scales)}, test grid {test_grid.rotations}x{len(test_grid.scales)}; "
                  f"{data.transitions} random folds; {steps} training steps; {cfg.eval.trials} trials per goal.")
        table = write_report(methods, out, header)
        res = methods[cfg.method]
        trials = cfg.eval.trials
        longest = max(len(t) for ev in res.values() for t in ev.iou)
        padded = {g: pad_iou_curves(ev.iou, longest) for g, ev in res.items()}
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
        (out / "metrics.json").write_text(json.dumps({"config": flat_config(cfg), "metrics": metrics}, indent=2))
        print(header + "\n\n" + table + f"\n\nsuccess_rate {metrics['success_rate']:.3f}; wrote {out} in {metrics['seconds']:.0f} s")
        return metrics
    finally:
        if logger is not None:
            logger.close()
