"""How repeatably the robot's goal programs reach their goals on the physical backend, side by side per setting.

    python benchmarks/sapien_goal_repeatability.py                                  # defaults, d) e) f), seeds 0 and 1
    python benchmarks/sapien_goal_repeatability.py --variants=default,lift0.5,move1.3
    python benchmarks/sapien_goal_repeatability.py --goals=paper --seeds=1 --sheets=runs/repeatability
    python benchmarks/sapien_goal_repeatability.py --goals=double_triangle --seeds=4 --double_triangle_pick=0.014,0

For each variant and seed, one env (64 px) makes each goal with ``make_goal`` (the program from the
exact flat start) and then runs the same program from ``--trials`` jittered flat starts (+-2 deg, +-4 mm),
scoring each end state against the goal with the env's success measure -- the issue's bar is >= 9 of
10 per goal. Prints one Markdown table: successes pooled over the seeds, the worst mismatch, and the
median seconds per fold of the trials (each program's wall time from its reset, over its folds; run
variants in one command to compare them side by side). With
``--sheets`` it also writes, per variant, seed and goal, a picture of the goal beside every trial's end.
``tests/test_sapien_goals.py`` asserts the bar for the defaults (seed 1).

The image measure is checked against the simulator's state: each trial's towel is compared with the
goal's particle by particle (the same mesh), after the rigid motion in the table's plane that fits them
best (``state_rms``: the RMS distance, heights included, printed in cm). A second table gives, per goal, the largest
state RMS among the trials the measure passed and the smallest among those it failed: where they
overlap, the image verdict and the state disagree. ``--save`` keeps every goal and trial (images and
particle positions, ``<variant>_seed<k>_<goal>.npz``), so another measure can score the same trials
without simulating them again; it refuses a folder that already holds one of those files.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from envs import ResetMode, SuccessMeasure, make_env  # noqa: E402
from envs.goals import GOALS, PAPER_GOALS, FoldProgram, GoalProgramFailed, double_triangle, make_goal, run_program  # noqa: E402
from envs.newton_cloth import ClothConfig  # noqa: E402
from envs.pictures import image_sheet, save_png, upscale  # noqa: E402

from sapien_variants import VARIANTS  # noqa: E402  (benchmarks/, beside this script)


def state_rms(q, goal_q) -> float:
    """RMS distance (m) between two towel states' particles after the rigid motion in the table's plane
    (rotation and shift, least squares) that brings ``q`` closest to ``goal_q``; heights as they are."""
    a, b = q[:, :2] - q[:, :2].mean(axis=0), goal_q[:, :2] - goal_q[:, :2].mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    rot = u @ np.diag([1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    d2 = ((a @ rot - b) ** 2).sum(axis=1) + (q[:, 2] - goal_q[:, 2]) ** 2
    return float(np.sqrt(d2.mean()))


def saved_trials_path(save: Path, variant: str, seed: int, goal: str) -> Path:
    """Where ``--save`` keeps one variant's, seed's and goal's goal and trials."""
    return save / f"{variant}_seed{seed}_{goal}.npz"


def run(
    variant: str, seed: int, goals: list[str], trials: int, sheets: Path | None, seconds_per_fold: list[float],
    save: Path | None = None, programs: dict[str, FoldProgram] | None = None,
) -> dict[str, tuple[list[float], list[float], list[bool]] | None]:
    """Each goal's trial mismatches, state RMS (m) and the measure's verdicts (None: no goal could be made);
    appends each trial's seconds per fold (wall time of the whole program from its reset, divided by its folds) to
    ``seconds_per_fold``. ``programs`` runs other programs under some goals' names."""
    _, cloth_kw, env_kw = VARIANTS[variant]
    env = make_env("sapien", resolution=64, seed=seed, cloth=ClothConfig(**cloth_kw), **env_kw)
    out = {}
    try:
        for goal in goals:
            program = (programs or {}).get(goal, goal)
            try:
                made = make_goal(env, program)
            except GoalProgramFailed as err:  # no clean run to make the goal from: nothing to compare with
                print(f"  {variant} seed {seed}: {err}", flush=True)
                out[goal] = None
                continue
            goal_q = env.towel.positions().copy()
            pictures, titles, mismatches, rms, ends, end_qs = [upscale(made.pixels, 128)], ["goal"], [], [], [], []
            successes = []
            for i in range(trials):
                t0 = time.perf_counter()
                result = run_program(env, program, reset=ResetMode.FLAT_JITTERED, goal_pixels=made.pixels)
                seconds_per_fold.append((time.perf_counter() - t0) / len(result.statuses))
                mismatches.append(float(result.final["goal_mismatch"]))
                successes.append(bool(result.final["success"]))
                end_qs.append(env.towel.positions().copy())
                rms.append(state_rms(end_qs[-1], goal_q))
                ends.append(result.pixels)
                pictures.append(upscale(result.pixels, 128))
                titles.append(f"{i}: {mismatches[-1]:.3f}")
            out[goal] = (mismatches, rms, successes)
            print(f"  {variant} seed {seed} {goal}: " + " ".join(f"{m:.3f} ({100 * r:.1f} cm)" for m, r in zip(mismatches, rms)),
                  flush=True)
            if save is not None:
                save.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(
                    saved_trials_path(save, variant, seed, goal), goal_pixels=made.pixels, goal_positions=goal_q,
                    pixels=np.stack(ends), positions=np.stack(end_qs), mismatch=np.array(mismatches), success=np.array(successes),
                )
            if sheets is not None:
                sheets.mkdir(parents=True, exist_ok=True)
                save_png(sheets / f"{variant}_seed{seed}_{goal}.png", image_sheet(pictures, titles, columns=6))
    finally:
        env.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="default", help=f"comma-separated, from {sorted(VARIANTS)}")
    ap.add_argument("--goals", default="triangle,double_straight,double_triangle", help="'paper' or goal names")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--sheets", default="", help="folder for the goal-and-trials pictures (none if empty)")
    ap.add_argument("--save", default="", help="folder for every goal's and trial's images and particles (none if empty)")
    ap.add_argument("--double_triangle_pick", default="", metavar="ALONG,ACROSS",
                    help="the double triangle's second pick, metres in from the triangle's tip along the first crease "
                         "and across it (default: the program's, 0.045,0.03; 0.014,0 picks at the tip)")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    goals = list(PAPER_GOALS) if args.goals == "paper" else [g for g in args.goals.split(",") if g]
    bad = [v for v in variants if v not in VARIANTS] + [g for g in goals if g not in GOALS]
    if bad:
        ap.error(f"unknown variants or goals {bad}; variants: {sorted(VARIANTS)}, goals: {sorted(GOALS)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if args.trials < 1:
        ap.error(f"--trials must be >= 1, got {args.trials}")
    programs = {}
    if args.double_triangle_pick:
        try:
            programs["double_triangle"] = double_triangle(*(float(x) for x in args.double_triangle_pick.split(",", 1)))
        except (TypeError, ValueError) as err:
            ap.error(f"--double_triangle_pick={args.double_triangle_pick!r}: {err}")
    sheets = Path(args.sheets) if args.sheets else None
    save = Path(args.save) if args.save else None
    if save is not None:
        planned = (saved_trials_path(save, v, k, g) for v in variants for k in seeds for g in goals)
        kept = [str(path) for path in planned if path.exists()]
        if kept:
            ap.error(f"--save={args.save} already holds {kept}: saved trials are not overwritten; choose another folder")
    start = time.time()
    rows = []
    for variant in variants:
        pooled, seconds = {g: ([], [], []) for g in goals}, []
        for seed in seeds:
            for goal, got in run(variant, seed, goals, args.trials, sheets, seconds, save, programs).items():
                had = pooled[goal]
                pooled[goal] = None if got is None or had is None else tuple(a + b for a, b in zip(had, got))
        rows.append((variant, pooled, seconds))
    m = SuccessMeasure()  # the env's measure: the default
    measure = f"mismatch <= {m.max_mismatch} of the goal's area and <= {m.max_mismatch_area_m2 * 1e4:g} cm^2"
    if programs:
        print(f"\nThe double triangle's second fold: {programs['double_triangle'].folds[1]}")
    print(f"\nGoal programs from jittered flat starts, 64 px, seeds {seeds}, {args.trials} trials per seed; "
          f"success by the env's measure ({measure}) ({platform.machine()}, {os.cpu_count()} CPUs, {time.time() - start:.0f} s)\n")
    print("| variant | change | " + " | ".join(goals) + " | s/fold (median of trials) | vs first |")
    print("|---|---|" + "---|" * (len(goals) + 2))
    first = statistics.median(rows[0][2]) if rows[0][2] else float("nan")
    for variant, pooled, seconds in rows:
        cells = ["no goal (a fold of its program flagged)" if got is None else
                 f"{sum(got[2])}/{len(got[0])} (worst {max(got[0]):.2f})" for got in pooled.values()]
        median = statistics.median(seconds) if seconds else float("nan")
        cells += [f"{median:.2f}", f"{median / first:.2f}x"]
        print(f"| {variant} | {VARIANTS[variant][0]} | " + " | ".join(cells) + " |")
    print("\nThe measure's verdicts against the towel's state (RMS distance to the goal's particles after the best rigid "
          "motion, cm): the largest among the trials it passed / the smallest among those it failed\n")
    print("| variant | " + " | ".join(goals) + " |")
    print("|---|" + "---|" * len(goals))
    for variant, pooled, _ in rows:
        cells = []
        for got in pooled.values():
            if got is None:
                cells.append("no goal")
                continue
            passed = [r for r, ok in zip(got[1], got[2]) if ok]
            failed = [r for r, ok in zip(got[1], got[2]) if not ok]
            cells.append(f"{100 * max(passed):.1f}" if passed else "none passed")
            cells[-1] += f" / {100 * min(failed):.1f}" if failed else " / none failed"
        print(f"| {variant} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
