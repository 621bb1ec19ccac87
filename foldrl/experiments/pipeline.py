"""The whole experiment: collect (or resume) the random dataset, train (or resume), evaluate, report.

Evaluated under one protocol (:mod:`foldrl.evaluation.protocol`): the trained policy on the training grid,
the scaled policy also on the finer test-time grid (16 rotations x 5 scales, no retraining), the
other method trained on the same dataset (the no-scale ablation beside the scaled method), the
random data-collection policy, the oracle that replays each goal's program (upper bound), and the
grid oracle, that program snapped to the training grid (the upper bound of a learned policy there).
Outputs under ``out``: ``results.md`` / ``results.csv`` (goals x methods, successes out of trials),
``iou_curves.png``, ``rollout_<goal>.gif`` and ``heatmap_<goal>.png`` for the trained policy, and
``train/`` (checkpoint, losses; ``train_<other>/`` for the ablation trained on the same dataset when
``eval.ablation``) -- the dataset lives where ``collect.out`` says.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from envs import ResetMode, reset_request
from envs.goals import GOALS
from envs.pictures import upscale
from foldrl.agent.action_grid import TEST_GRID
from foldrl.agent.policies import GreedyFoldPolicy, RandomFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.agent.training import TrainConfig, check_train_config, load_q, train
from foldrl.config import check_output_folder, config_to_dict
from foldrl.data.collection import collect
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
from foldrl.evaluation.reporting import plot_iou_curves, save_heatmap_figure, save_rollout_gif
from foldrl.settings import BASELINES, PRESET_HELP, PRESETS, EvalConfig, PipelineConfig

__all__ = [
    "BASELINES", "EvalConfig", "check_eval", "PipelineConfig", "PIPELINE_PRESETS", "baseline_policies", "greedy_policy", "eval_env", "evaluate_methods",
    "run_pipeline", "write_report",
]




PIPELINE_PRESETS, PIPELINE_PRESET_HELP = PRESETS, PRESET_HELP  # the one preset table (foldrl.settings)
PIPELINE_FIXED = {
    "train.dataset": "the pipeline trains on the dataset at --collect.out",
    "train.out": "the pipeline trains into <out>/train (set --out)",
    "train.method": "the recipe's method (recipes/dqn_scaled.py or recipes/dqn_noscale.py)",
}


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


def run_pipeline(cfg: PipelineConfig) -> dict:
    start = time.time()
    method = cfg.train.method
    out = Path(cfg.out or f"runs/dqn_{method}_{cfg.collect.env.backend}_{cfg.collect.env.resolution}px")
    check_eval(cfg.eval)
    check_output_folder(out)
    check_train_config(TrainConfig(**{**config_to_dict(cfg.train), "out": str(out / "train")}))
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))

    data = collect(cfg.collect)

    def train_method(name: str, folder: str):
        train_cfg = TrainConfig(**{**config_to_dict(cfg.train), "method": name, "dataset": str(data.path), "out": str(out / folder)})
        return train(train_cfg), load_q(out / folder / "checkpoint.pt", compute=cfg.train.compute)

    trained, q = train_method(method, "train")

    env = eval_env(cfg.collect.env, cfg.eval)
    policies = {method: greedy_policy(q)}
    if q.scaled and cfg.eval.test_grid:
        policies[f"{method} 16x5"] = greedy_policy(q.with_grid(TEST_GRID))
    other = "noscale" if method == "scaled" else "scaled"
    if cfg.eval.ablation:
        trained_other, q_other = train_method(other, f"train_{other}")
        policies[other] = greedy_policy(q_other)
    if cfg.eval.baselines:
        policies |= baseline_policies(env, cfg.collect.grid.make(), cfg.collect.centre_bias, cfg.eval.seed, cfg.eval.baselines)
    methods = evaluate_methods(env, policies, cfg.eval, journal_dir=out / "trials")
    header = (
        f"Backend `{cfg.collect.env.backend}` at {cfg.collect.env.resolution} px; dataset {data.transitions} random folds "
        f"({data.path}{'; found complete, nothing collected' if data.collected_now == 0 else ''}); {method} trained {trained.steps} steps (mean loss {trained.final_loss:.4f}"
        f"{', early stop' if trained.stopped_early else ''})"
        + (f", {other} {trained_other.steps} steps (mean loss {trained_other.final_loss:.4f})" if cfg.eval.ablation else "")
        + f"; {cfg.eval.trials} trials per goal, up to "
        f"{cfg.eval.max_folds} folds, from flat starts with small random rotation/offset."
    )
    table = write_report(methods, out, header)

    # pictures of the trained policy: a rollout GIF and the Q heatmap of its first fold, per goal
    for goal, ev in methods[method].items():
        goal_pixels = ev.goal_pixels
        if ev.frames:
            save_rollout_gif(ev.frames[0], upscale(goal_pixels), out / f"rollout_{goal}.gif")
        td = env.reset(reset_request(ResetMode.FLAT, goal_pixels))
        td = GreedyFoldPolicy(q, keep_heatmaps=True)(td)
        save_heatmap_figure(out / f"heatmap_{goal}.png", td["pixels"].numpy(), td["q_heatmap"].numpy(), goal_pixels,
                            td["action"].tolist())
    seconds = time.time() - start
    summary = {"out": str(out), "dataset": str(data.path), "train_steps": trained.steps, "seconds": seconds,
               "results": {m: {g: ev.success_count for g, ev in res.items()} for m, res in methods.items()}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(header + "\n\n" + table + f"\n\nwrote {out} in {seconds:.0f} s")
    return summary


def pipeline_main(argv=None, method: str = "scaled") -> int:
    """Command-line entry of the dqn recipes: ``--key=value`` settings, presets, clear errors."""
    from foldrl.cli import run_recipe
    from foldrl.config import apply_overrides, parse_config

    def body():
        base = apply_overrides(PipelineConfig(), {"train.method": method})
        cfg = parse_config(base, argv, PIPELINE_PRESETS, prog=f"recipes/dqn_{method}.py",
                           preset_help=PIPELINE_PRESET_HELP, fixed=PIPELINE_FIXED)
        if cfg.collect.env.resolution >= 200 and cfg.train.steps >= 20000:
            print(f"note: the paper's scale ({cfg.collect.env.resolution} px, {cfg.train.steps} steps) trains for ~34 h on "
                  "a 2-core CPU; --preset=cpu takes ~20 min, --preset=tiny ~30 s (--help lists the presets)", file=sys.stderr)
        run_pipeline(cfg)

    return run_recipe(body)
