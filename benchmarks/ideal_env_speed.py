"""Milliseconds per fold (fold + render + goal scoring) of the analytic env, side by side per resolution.

    python benchmarks/ideal_env_speed.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from envs import ResetMode, make_env, reset_request
from envs.goals import run_program
from foldrl.agent.policies import RandomFoldPolicy


def per_fold_ms(resolution: int, folds: int = 100, with_goal: bool = False) -> float:
    env = make_env("ideal", resolution=resolution, seed=0, max_folds=10**6)
    policy = RandomFoldPolicy(seed=0)
    goal = run_program(env, "triangle").pixels if with_goal else np.zeros((resolution, resolution, 3), np.uint8)
    td = env.reset(reset_request(ResetMode.FLAT, goal))
    times = []
    for i in range(folds):
        if i % 5 == 0:
            td = env.reset(reset_request(ResetMode.SOFT, goal))
        td = policy(td)
        t = time.perf_counter()
        td = env.step(td)["next"]
        times.append(time.perf_counter() - t)
    return 1000 * float(np.median(times))


def main() -> None:
    torch.set_num_threads(1)
    print("IdealFoldEnv, one CPU thread, median ms per step over 100 random folds")
    print("| resolution | fold + render | fold + render + success scoring | scoring share |")
    print("|---|---|---|---|")
    for res in (64, 100, 200):
        plain = per_fold_ms(res)
        scored = per_fold_ms(res, with_goal=True)
        print(f"| {res} px | {plain:.1f} ms | {scored:.1f} ms | {1 - plain / scored:.0%} |")


if __name__ == "__main__":
    main()
