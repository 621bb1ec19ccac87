"""Methods side by side under the protocol: the baselines, the greedy policy of a net, one
evaluation of them all on the same goal images, and the report (``results.md`` / ``.csv``, IoU curves).

Used by the experiment runner, ``recipes/evaluate.py``, ``recipes/random_baseline.py`` and the
learning curve, so that every table in the project comes from the same trial loop.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from envs.goals import GOALS
from foldrl.agent.policies import GreedyFoldPolicy, RandomFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.evaluation.protocol import (
    GoalEvaluation,
    OracleProgramPolicy,
    TrialJournal,
    evaluate_policy,
    goal_images,
    images_fingerprint,
    policy_fingerprint,
    results_table,
)
from foldrl.evaluation.reporting import plot_iou_curves
from foldrl.settings import BASELINES, EvalConfig

__all__ = ["BASELINES", "baseline_policies", "check_eval", "eval_env", "evaluate_methods", "greedy_policy", "write_report"]


def greedy_policy(q: PixelQ):
    """The greedy policy of ``q`` as a policy factory per goal (the goal is in the observation)."""
    return lambda goal: GreedyFoldPolicy(q)


def eval_env(env_cfg, eval_cfg: EvalConfig):
    """The env of the protocol (the trial loop, not the env, bounds the folds)."""
    return env_cfg.make(seed=eval_cfg.seed, max_folds=max(10, eval_cfg.max_folds))


def check_eval(cfg: EvalConfig) -> None:
    """Refuse unknown goal or baseline names before any work starts."""
    unknown = [g for g in cfg.goals if g not in GOALS]
    if unknown:
        raise ValueError(f"--eval.goals: unknown goal(s) {unknown}; choose from {list(GOALS)}")
    unknown = [b for b in cfg.baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f"--eval.baselines: unknown baseline(s) {unknown}; choose from {list(BASELINES)} (empty: none)")


def baseline_policies(env, grid, centre_bias: float, seed: int, names=BASELINES) -> dict:
    """The baselines ``names`` (in the order of ``BASELINES``): the random data-collection policy, the
    program oracle and the grid oracle (the program snapped to ``grid``, the learned policy's bins),
    as policy factories per goal."""
    makers = {
        "random": lambda goal: RandomFoldPolicy(grid, centre_bias, seed=seed),
        "oracle": lambda goal: OracleProgramPolicy(env, goal),
        "grid_oracle": lambda goal: OracleProgramPolicy(env, goal, grid),
    }
    return {name: makers[name] for name in BASELINES if name in names}


def evaluate_methods(env, policies: dict, cfg: EvalConfig, goals_pixels: dict | None = None,
                     journal_dir: str | Path | None = None) -> dict[str, dict[str, GoalEvaluation]]:
    """Every policy under the protocol on the same goal images (``goals_pixels``, made here when not
    given). With ``journal_dir``, each method's finished trials are kept there as they end
    (``<method>.jsonl``) and a rerun continues after the last one, for the same policy (its
    parameters and random state), goal images and settings."""
    goals = list(cfg.goals) or list(GOALS)
    pictures = goals_pixels if goals_pixels is not None else goal_images(env, goals)
    results = {}
    for name, make in policies.items():
        journal = None
        if journal_dir is not None:
            settings = {"method": name, "policy": policy_fingerprint(make(goals[0])), "goals": goals,
                        "goal_images": images_fingerprint({g: pictures[g] for g in goals}), "trials": cfg.trials,
                        "max_folds": cfg.max_folds, "seed": cfg.seed}
            journal = TrialJournal(Path(journal_dir) / f"{name.replace(' ', '_')}.jsonl", settings)
        results[name] = evaluate_policy(env, make, goals=goals, trials=cfg.trials, max_folds=cfg.max_folds,
                                        seed=cfg.seed, progress=cfg.progress, label=name, goals_pixels=pictures,
                                        journal=journal)
    return results


def write_report(methods: dict[str, dict[str, GoalEvaluation]], out: Path, header: str = "") -> str:
    """``results.md`` (``header``, then goals x methods), ``results.csv`` and ``iou_curves.png`` under
    ``out``; returns the table."""
    out.mkdir(parents=True, exist_ok=True)
    table = results_table(methods)
    (out / "results.md").write_text((header + "\n\n" if header else "") + table + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["goal", "method", "successes", "trials", "mean_folds"])
        for method, res in methods.items():
            for goal, ev in res.items():
                writer.writerow([goal, method, ev.success_count, len(ev.successes), f"{np.mean(ev.folds_used):.2f}"])
    plot_iou_curves(methods, out / "iou_curves.png")
    return table
