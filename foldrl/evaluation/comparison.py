"""Methods side by side under the protocol: the baselines, the greedy policy of a net, one
evaluation of them all on the same goal images, and the report (``results.md`` / ``.csv``, IoU curves).

Used by the experiment runner, ``recipes/evaluate.py``, ``recipes/random_baseline.py`` and the
learning curve, so that every table in the project comes from the same trial loop.
"""

from __future__ import annotations

import csv
import functools
from pathlib import Path

import numpy as np

from envs.goals import GOALS, PAPER_GOALS
from foldrl.agent.policies import GreedyFoldPolicy, RandomFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.evaluation.protocol import (
    STARTS,
    GoalEvaluation,
    OracleProgramPolicy,
    TrialJournal,
    evaluate_policies,
    goal_images,
    images_fingerprint,
    policy_fingerprint,
    results_table,
)
from foldrl.evaluation.reporting import plot_iou_curves
from foldrl.settings import BASELINES, EvalConfig

__all__ = ["BASELINES", "GreedyPolicies", "ProgramPolicies", "RandomPolicies", "baseline_policies", "check_eval", "eval_env",
           "evaluate_methods", "greedy_policy", "write_report"]


class GreedyPolicies:
    """``(goal, env)`` -> the greedy policy of ``q`` (the goal is in the observation). The policy
    factories here are plain objects, so that evaluation workers can be sent them."""

    def __init__(self, q: PixelQ) -> None:
        self.q = q

    def __call__(self, goal: str, env) -> GreedyFoldPolicy:
        return GreedyFoldPolicy(self.q)


class RandomPolicies:
    """``(goal, env)`` -> the random data-collection policy on ``grid`` (seeded per trial)."""

    def __init__(self, grid, centre_bias: float) -> None:
        self.grid, self.centre_bias = grid, centre_bias

    def __call__(self, goal: str, env) -> RandomFoldPolicy:
        return RandomFoldPolicy(self.grid, self.centre_bias, seed=0)


class ProgramPolicies:
    """``(goal, env)`` -> the goal's program (the oracle), or with ``grid`` that program snapped to
    it (the grid oracle), placed on ``env``'s towel."""

    def __init__(self, grid=None) -> None:
        self.grid = grid

    def __call__(self, goal: str, env) -> OracleProgramPolicy:
        return OracleProgramPolicy(env, goal, self.grid)


def greedy_policy(q: PixelQ) -> GreedyPolicies:
    """The greedy policy of ``q`` as a policy factory."""
    return GreedyPolicies(q)


def eval_env(env_cfg, eval_cfg: EvalConfig):
    """The env of the protocol (the trial loop, not the env, bounds the folds)."""
    return env_cfg.make(seed=eval_cfg.seed, max_folds=max(10, eval_cfg.max_folds))


def named_goals(goals) -> tuple[str, ...]:
    """``--eval.goals`` as goal names: ``paper`` stands for the paper's six goals."""
    return PAPER_GOALS if tuple(goals) == ("paper",) else tuple(goals)


def check_eval(cfg: EvalConfig, env_cfg=None) -> None:
    """Refuse unknown goal or baseline names, and workers that ``env_cfg``'s backend cannot have,
    before any work starts; ``goals`` ``paper`` becomes the paper's six goals (in place)."""
    cfg.goals = named_goals(cfg.goals)
    unknown = [g for g in cfg.goals if g not in GOALS]
    if unknown:
        raise ValueError(f"--eval.goals: unknown goal(s) {unknown}; choose from {list(GOALS)}")
    unknown = [b for b in cfg.baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f"--eval.baselines: unknown baseline(s) {unknown}; choose from {list(BASELINES)} (empty: none)")
    if cfg.workers < 1:
        raise ValueError(f"--eval.workers must be >= 1, got {cfg.workers!r}")
    if cfg.seed < 0:
        raise ValueError(f"--eval.seed must be >= 0, got {cfg.seed!r}")
    if env_cfg is not None:
        env_cfg.check_workers(cfg.workers, "--eval.workers")


def baseline_policies(grid, centre_bias: float, names=BASELINES) -> dict:
    """The baselines ``names`` (in the order of ``BASELINES``): the random data-collection policy, the
    program oracle and the grid oracle (the program snapped to ``grid``, the learned policy's bins),
    as policy factories."""
    makers = {"random": RandomPolicies(grid, centre_bias), "oracle": ProgramPolicies(), "grid_oracle": ProgramPolicies(grid)}
    return {name: makers[name] for name in BASELINES if name in names}


def evaluate_methods(env, policies: dict, cfg: EvalConfig, goals_pixels: dict | None = None,
                     journal_dir: str | Path | None = None, env_cfg=None) -> dict[str, dict[str, GoalEvaluation]]:
    """Every policy under the protocol on the same goal images (``goals_pixels``, made here when not
    given), the trials of all of them on ``cfg.workers`` processes (each builds its env from
    ``env_cfg``, needed when there are several). With ``journal_dir``, each method's finished trials
    are kept there as they end (``<method>.jsonl``) and a rerun runs only those it lacks, for the same
    policy (its parameters), goal images and settings."""
    goals = list(cfg.goals) or list(GOALS)
    pictures = goals_pixels if goals_pixels is not None else goal_images(env, goals)
    journals = {}
    if journal_dir is not None:
        for name, make in policies.items():
            settings = {"method": name, "policy": policy_fingerprint(make(goals[0], env)), "goals": goals,
                        "goal_images": images_fingerprint({g: pictures[g] for g in goals}), "trials": cfg.trials,
                        "max_folds": cfg.max_folds, "seed": cfg.seed, "starts": STARTS}
            journals[name] = TrialJournal(Path(journal_dir) / f"{name.replace(' ', '_')}.jsonl", settings)
    return evaluate_policies(env, policies, goals=goals, trials=cfg.trials, max_folds=cfg.max_folds, seed=cfg.seed,
                             progress=cfg.progress, goals_pixels=pictures, journals=journals, workers=cfg.workers,
                             env_factory=None if env_cfg is None else functools.partial(eval_env, env_cfg, cfg))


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
