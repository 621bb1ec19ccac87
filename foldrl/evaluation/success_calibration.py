"""Calibrating the success measure of a fold env: does it accept the goals' own programs, and
reject everything else?

For every goal of the library, from the standard start (``ResetMode.FLAT_JITTERED``: flat and
centred up to the env's small random rotation/offset), against the goal image made from the exact
flat start:

* ``program``: the goal's own fold program, ``trials`` times: the mismatch it ends with, and how
  often the env's measure calls it a success (must be >= 95%);
* ``start``: the mismatch of the untouched start (an empty episode must not count);
* ``other goals``: the smallest mismatch that another goal's program reaches (goals must be told
  apart);
* ``random``: the random data-collection policy, ``trials`` episodes of up to ``random_folds`` folds:
  how often it succeeds (must be rare) and the smallest mismatch it reaches.

Each goal is judged against its own threshold (``SuccessMeasure.threshold``: ``max_mismatch`` of
the goal's fabric area, at most ``max_mismatch_area_m2``), so the report gives each goal's area and
threshold and names every goal whose ranges overlap it. The recommended ``max_mismatch`` lies
midway between the worst per-goal 95th percentile of the program mismatch and the smallest mismatch
of anything that is not the goal (the start state, another goal's program), rounded to 0.005: equal
margins on both sides; the recommended ``max_mismatch_area_m2`` the same in disagreeing area
(mismatch x goal area), rounded to 0.5 cm^2. The report says whether the two ranges separate at all.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm.auto import tqdm

from envs import FoldEnv, ResetMode, reset_request
from envs.goals import GOALS, make_goal, run_program
from foldrl.agent.policies import RandomFoldPolicy

__all__ = ["GoalCalibration", "CalibrationReport", "calibrate_success"]


@dataclass
class GoalCalibration:
    goal: str
    program_mismatch: list[float]
    program_successes: int
    start_mismatch: float
    other_goals_min: float
    random_successes: int
    random_min: float
    random_trials: int = 0
    goal_area_m2: float = math.nan  # the goal's fabric area as the camera sees it
    threshold: float = math.nan  # the largest mismatch that satisfies this goal

    @property
    def trials(self) -> int:
        return len(self.program_mismatch)

    @property
    def program_p95(self) -> float:
        return float(np.percentile(self.program_mismatch, 95))

    @property
    def non_goal_min(self) -> float:
        """The smallest mismatch of anything that is not this goal (its start, another goal's program)."""
        return min(self.start_mismatch, self.other_goals_min)

    @property
    def separates(self) -> bool:
        """The program's p95 meets this goal's threshold and nothing else does."""
        return self.program_p95 <= self.threshold < self.non_goal_min


@dataclass
class CalibrationReport:
    backend: str
    resolution: int
    trials: int
    random_folds: int
    measure: dict
    jitter: dict
    goals: list[GoalCalibration] = field(default_factory=list)

    @property
    def worst_program_p95(self) -> float:
        return max(g.program_p95 for g in self.goals)

    @property
    def recommended_threshold(self) -> float:
        return round((self.worst_program_p95 + self.separation) / 2 / 0.005) * 0.005

    @property
    def separation(self) -> float:
        """Smallest mismatch of anything that is not the goal (start state or another goal's program)."""
        return min(g.non_goal_min for g in self.goals)

    @property
    def worst_program_p95_area_m2(self) -> float:
        return max(g.program_p95 * g.goal_area_m2 for g in self.goals)

    @property
    def separation_area_m2(self) -> float:
        """Smallest disagreeing area of anything that is not the goal."""
        return min(g.non_goal_min * g.goal_area_m2 for g in self.goals)

    @property
    def recommended_area_m2(self) -> float:
        return round((self.worst_program_p95_area_m2 + self.separation_area_m2) / 2 / 0.5e-4) * 0.5e-4

    def markdown(self) -> str:
        m = self.measure
        lines = [
            f"Backend `{self.backend}` at {self.resolution} px; {self.trials} trials per goal from "
            f"`FLAT_JITTERED` (rotation +-{self.jitter['deg']} deg, offset +-{self.jitter['m'] * 1000:.0f} mm); "
            f"random policy: up to {self.random_folds} folds per episode. Measure: max_mismatch "
            f"{m['max_mismatch']}, max_mismatch_area_m2 {m['max_mismatch_area_m2']}, shade_tolerance "
            f"{m['shade_tolerance']}, shade_blur_m {m['shade_blur_m']}, ignore_thinner_than_m {m['ignore_thinner_than_m']}.",
            "",
            "| goal | goal area (cm^2) | threshold | program successes | program mismatch p50 / p95 / max | start mismatch "
            "| other goals (min) | random successes | random (min) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for g in self.goals:
            pm = g.program_mismatch
            lines.append(
                f"| {g.goal} | {g.goal_area_m2 * 1e4:.0f} | {g.threshold:.3f} | {g.program_successes}/{g.trials} | {np.median(pm):.3f} / {g.program_p95:.3f} / "
                f"{max(pm):.3f} | {g.start_mismatch:.3f} | {g.other_goals_min:.3f} | "
                + (f"{g.random_successes}/{g.random_trials} | {g.random_min:.3f} |" if g.random_trials else "not run | - |")
            )
        ok = "separate" if self.worst_program_p95 < self.separation else "do NOT separate"
        ok_area = "separate" if self.worst_program_p95_area_m2 < self.separation_area_m2 else "do NOT separate"
        overlap = [g.goal for g in self.goals if not g.separates]
        lines += [
            "",
            f"Worst program p95 {self.worst_program_p95:.3f}; smallest non-goal mismatch {self.separation:.3f}: the "
            f"ranges {ok}. Recommended max_mismatch (midway): {self.recommended_threshold:.3f}; in use: "
            f"{m['max_mismatch']}.",
            f"In disagreeing area: worst program p95 {self.worst_program_p95_area_m2 * 1e4:.1f} cm^2; smallest non-goal "
            f"{self.separation_area_m2 * 1e4:.1f} cm^2: the ranges {ok_area}. Recommended max_mismatch_area_m2 (midway): "
            f"{self.recommended_area_m2:.5f}; in use: {m['max_mismatch_area_m2']}.",
            "With each goal's threshold in use: "
            + (f"the program's p95 over it, or the start or another goal's program within it, on {', '.join(overlap)}."
               if overlap else "every goal's program p95 within it, its start and the other goals' programs over it."),
        ]
        return "\n".join(lines)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["recommended_threshold"] = self.recommended_threshold
        d["separation"] = self.separation
        d["recommended_area_m2"] = self.recommended_area_m2
        d["separation_area_m2"] = self.separation_area_m2
        return d


def calibrate_success(
    env: FoldEnv, *, trials: int = 20, random_folds: int = 5, seed: int = 0, goals=None, progress: bool = True,
    random_trials: int | None = None,
) -> CalibrationReport:
    """``random_trials`` (default ``trials``; 0 skips them) random-policy episodes per goal."""
    random_trials = trials if random_trials is None else random_trials
    if trials < 1 or random_folds < 1 or random_trials < 0:
        raise ValueError(
            f"trials and random_folds must be >= 1 and random_trials >= 0, got {trials!r}, {random_folds!r}, {random_trials!r}"
        )
    unknown = [n for n in (goals or ()) if n not in GOALS]
    if unknown:
        raise ValueError(f"unknown goals {unknown}; the library has {sorted(GOALS)}")
    names = list(goals or GOALS)
    env.set_seed(seed)
    policy = RandomFoldPolicy(seed=seed)
    goal_images = {n: make_goal(env, n).pixels for n in names}
    report = CalibrationReport(
        backend=env.backend_name,
        resolution=env.camera.resolution,
        trials=trials,
        random_folds=random_folds,
        measure=asdict(env.success_measure),
        jitter={"deg": env.flat_jitter_deg, "m": env.flat_jitter_m},
    )
    bar = tqdm(total=len(names) * (trials + random_trials + len(names)), desc="calibrating success", disable=not progress)
    for name in names:
        goal = goal_images[name]
        mismatch, successes = [], 0
        for _ in range(trials):
            final = run_program(env, name, reset=ResetMode.FLAT_JITTERED, goal_pixels=goal).final
            mismatch.append(float(final["goal_mismatch"]))
            successes += bool(final["success"])
            bar.update()
        start = float(env.reset(reset_request(ResetMode.FLAT_JITTERED, goal))["goal_mismatch"])
        template = env.goal  # the goal as the env's measure prepared it
        others = []
        for other in names:
            if other != name:
                final = run_program(env, other, reset=ResetMode.FLAT_JITTERED, goal_pixels=goal).final
                others.append(float(final["goal_mismatch"]))
            bar.update()
        random_successes, random_min = 0, math.inf
        for _ in range(random_trials):
            td = env.reset(reset_request(ResetMode.FLAT_JITTERED, goal))
            rollout = env.rollout(random_folds, policy, tensordict=td, auto_reset=False, break_when_any_done=True)
            random_successes += bool(rollout["next", "success"].any())
            random_min = min(random_min, float(rollout["next", "goal_mismatch"].min()))
            bar.update()
        report.goals.append(
            GoalCalibration(
                goal=name,
                program_mismatch=mismatch,
                program_successes=successes,
                start_mismatch=start,
                other_goals_min=min(others) if others else math.inf,
                random_successes=random_successes,
                random_min=random_min,
                random_trials=random_trials,
                goal_area_m2=template.area_m2,
                threshold=env.success_measure.threshold(template),
            )
        )
    bar.close()
    return report
