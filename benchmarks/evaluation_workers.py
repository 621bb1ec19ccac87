"""Evaluation throughput: the same trials on one process and on ``--workers`` processes, side by side.

Each run evaluates the random policy and the grid oracle (8 x 3 bins) on ``--goals``, ``--trials``
trials each, up to ``--max_folds`` folds, from the evaluation's jittered flat starts. The times
include starting the workers and building their envs (what a user waits for), and the script checks
that every trial's IoU curve is the same on both (each trial is seeded on its own).

    python benchmarks/evaluation_workers.py                      # SAPIEN + Newton, 64 px, 2 workers
    python benchmarks/evaluation_workers.py --backend ideal --trials 20
"""

from __future__ import annotations

import argparse
import os
import time

from foldrl import env_workers
from foldrl.agent.action_grid import TRAIN_GRID
from foldrl.evaluation.comparison import baseline_policies, eval_env, evaluate_methods
from foldrl.settings import CENTRE_BIAS, EnvConfig, EvalConfig


def run(env_cfg: EnvConfig, workers: int, args) -> tuple[float, int, dict]:
    cfg = EvalConfig(trials=args.trials, max_folds=args.max_folds, goals=tuple(args.goals), baselines=(),
                     progress=False, workers=workers)
    env = eval_env(env_cfg, cfg)
    policies = baseline_policies(TRAIN_GRID, CENTRE_BIAS, ("random", "grid_oracle"))
    try:
        t0 = time.perf_counter()
        res = evaluate_methods(env, policies, cfg, env_cfg=env_cfg)
        wall = time.perf_counter() - t0
    finally:
        env.close()
    curves = {m: {g: ev.iou for g, ev in r.items()} for m, r in res.items()}
    folds = sum(len(c) - 1 for r in curves.values() for cs in r.values() for c in cs)
    return wall, folds, curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--backend", default="sapien")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--goals", nargs="+", default=["small_inward", "double_inward"])
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--max_folds", type=int, default=2)
    args = parser.parse_args()
    env_cfg = EnvConfig(backend=args.backend, resolution=args.resolution)
    cores = env_workers.cores()
    print(f"{args.backend} at {args.resolution} px, {cores} cores, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')}; "
          f"random + grid oracle on {', '.join(args.goals)}, {args.trials} trials each, up to {args.max_folds} folds")
    rows = []
    for workers in (1, args.workers):
        wall, folds, curves = run(env_cfg, workers, args)
        rows.append((workers, wall, folds, curves))
    base = rows[0][1]
    print("| workers | wall, s | folds | trials per hour | vs 1 worker |")
    print("|---|---|---|---|---|")
    trials = 2 * len(args.goals) * args.trials
    for workers, wall, folds, _ in rows:
        print(f"| {workers} | {wall:.1f} | {folds} | {3600 * trials / wall:.0f} | {base / wall:.2f}x |")
    same = rows[0][3] == rows[1][3]
    print(f"every trial's IoU curve the same on {args.workers} workers as on 1: {same}")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
