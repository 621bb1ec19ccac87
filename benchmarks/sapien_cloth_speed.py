"""Seconds per fold of the physical backend (SAPIEN Panda + Newton VBD towel), side by side per setting.

    python benchmarks/sapien_cloth_speed.py                       # the default settings and the levers
    python benchmarks/sapien_cloth_speed.py --variants=default    # one row
    python benchmarks/sapien_cloth_speed.py --parallel=2          # also folds/hour collecting on 2 workers
    python benchmarks/sapien_cloth_speed.py --random_folds=50     # also fold statuses of random folds per variant
    python benchmarks/sapien_cloth_speed.py --variants= --profile # only the solver's cost split by kernel

Each variant runs the same fold programs (triangle, double straight, double triangle: five folds of
13-26 cm, single and multi-layer) from flat resets in one process on one CPU thread, and reports the
median wall time per fold, where it went (cloth while carried, settle, IK, robot motion, render), and
the quality: the fabric-mask IoU of each program's end state against the analytic env's (which folds
exactly), and the peak edge stretch while the towel hangs from the fingers (``NewtonTowel.carry_stretch``:
cloth barely stretches, so a long edge there is the solver lagging behind the pull). The first
picture's shader compile and the kernels' compile are outside the timings.

``--random_folds=N`` also runs N random folds per variant (the random policy, a soft reset every 5
folds, as a collection does) and counts their fold statuses: how often the cloth is flagged
``SIM_UNSTABLE`` on crumpled, many-layered towels that the goal programs never make.

``--profile`` splits the cloth's time by what the solver does (elasticity, self-contact detection,
self-contact forces, DAT truncation, table contact, integration and grasp): the double triangle's
two folds are replayed with every Warp kernel launched and timed one by one instead of from the
captured graph. A launch alone costs more than inside the graph, so the cost of an empty launch is
subtracted from every launch; the shares are of the remaining kernel time.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from envs import make_env, reset_request  # noqa: E402
from envs.goals import fold_to_action, get_goal  # noqa: E402
from envs.newton_cloth import ClothConfig  # noqa: E402

from sapien_variants import VARIANTS  # noqa: E402  (benchmarks/, beside this script)

PROGRAMS = ("triangle", "double_straight", "double_triangle")
LEVERS = ("default", "fine", "free3.3_it4", "detect_once", "sub3.3_it4", "move0.7", "fixed_settle", "grid15")


def _ideal_masks(resolution: int) -> dict[str, np.ndarray]:
    env = make_env("ideal", resolution=resolution)
    out = {}
    for name in PROGRAMS:
        td = env.reset(reset_request("flat"))
        for fold in get_goal(name).for_towel(env.towel_size):
            td["action"] = fold_to_action(env, fold)
            td = env.step(td)["next"]
        out[name] = td["fabric_mask"].numpy()
    return out


def run_variant(name: str, resolution: int, reference: dict[str, np.ndarray]) -> dict:
    _, cloth_kw, env_kw = VARIANTS[name]
    env = make_env("sapien", resolution=resolution, cloth=ClothConfig(**cloth_kw), seed=0, **env_kw)
    env.reset(reset_request("flat"))  # shader compile and first frame, outside the timings
    env.timings.clear()
    fold_times, ious, stretch = [], {}, {}
    for program in PROGRAMS:
        td = env.reset(reset_request("flat"))
        for fold in get_goal(program).for_towel(env.towel_size):
            td["action"] = fold_to_action(env, fold)
            t = time.perf_counter()
            td = env.step(td)["next"]
            fold_times.append(time.perf_counter() - t)
            stretch[program] = max(stretch.get(program, 1.0), env.towel.carry_stretch)
        mask, ref = td["fabric_mask"].numpy(), reference[program]
        ious[program] = float((mask & ref).sum() / max(1, (mask | ref).sum()))
    n = len(fold_times)
    split = {k: env.timings.get(k, 0.0) / n for k in ("cloth", "settle", "ik", "robot", "render")}
    env.close()
    return {"median": statistics.median(fold_times), "mean": statistics.fmean(fold_times), "max": max(fold_times),
            "folds": fold_times, "split": split, "iou": ious, "stretch": stretch}


KERNEL_GROUPS = {  # Warp kernel key (prefix) -> what the solver is doing
    "solve_elasticity": "elasticity solve",
    "edge_colliding_edges_detection": "self-contact detection",
    "vertex_triangle_collision_detection": "self-contact detection",
    "compute_tri_aabbs": "self-contact detection",
    "compute_edge_aabbs": "self-contact detection",
    "compute_bvh_group_roots": "self-contact detection",
    "accumulate_self_contact_force_and_hessian": "self-contact forces",
    "apply_planar_truncation": "DAT truncation",
    "apply_truncation_ts": "DAT truncation",
    "scatter_particle_body_contact": "table contact",
    "create_narrow_phase": "table contact",
    "create_soft_contacts": "table contact",
    "verify_narrow_phase": "table contact",
    "compute_shape_aabbs": "table contact",
    "init_body_particle_contacts": "table contact",
    "update_duals_body_particle_contacts": "table contact",
    "_nxn_broadphase": "table contact",
    "forward_step": "integration and grasp",
    "update_velocity": "integration and grasp",
    "_kernels__locals__drive_grasp": "integration and grasp",
}


def kernel_profile(resolution: int, program: str = "double_triangle") -> dict[str, tuple[float, int]]:
    """Seconds and launches per solver task over ``program``'s folds, every kernel launched alone."""
    import warp as wp

    env = make_env("sapien", resolution=resolution, seed=0)
    td = env.reset(reset_request("flat"))
    towel = env.towel

    @wp.kernel
    def _empty(a: wp.array(dtype=float)):
        a[wp.tid()] = 0.0

    scratch = wp.zeros(1, dtype=float, device=towel.device)
    wp.launch(_empty, dim=1, inputs=[scratch], device=towel.device)
    t = time.perf_counter()
    for _ in range(2000):
        wp.launch(_empty, dim=1, inputs=[scratch], device=towel.device)
        wp.synchronize()
    empty = (time.perf_counter() - t) / 2000
    spent: dict[str, list] = {}
    launch, capture_launch = wp.launch, wp.capture_launch

    def timed(kernel, *a, **k):
        t0 = time.perf_counter()
        out = launch(kernel, *a, **k)
        wp.synchronize()
        key = getattr(kernel, "key", str(kernel))
        group = next((g for p, g in KERNEL_GROUPS.items() if key.startswith(p)), "other")
        entry = spent.setdefault(group, [0.0, 0])
        entry[0] += max(0.0, time.perf_counter() - t0 - empty)
        entry[1] += 1
        return out

    def replay(graph):  # the frame the graph holds, its kernels launched one by one
        wp.launch = timed
        try:
            towel._simulate_frame(bool(towel.grasped.size))
        finally:
            wp.launch = launch

    wp.capture_launch = replay
    try:
        for fold in get_goal(program).for_towel(env.towel_size):
            td["action"] = fold_to_action(env, fold)
            td = env.step(td)["next"]
    finally:
        wp.capture_launch = capture_launch
        env.close()
    return {g: (v[0], v[1]) for g, v in spent.items()}


def collection_rate(workers: int, resolution: int, folds: int) -> tuple[float, dict]:
    """Folds per hour of ``recipes/collect.py``'s random collection (soft resets every 5 folds) with
    ``workers`` processes, starting the workers and building their envs included, into a temporary
    folder; and the dataset's fold statuses."""
    import tempfile

    from foldrl.config import parse_config
    from foldrl.data.collection import collect
    from foldrl.data.dataset import FoldDataset
    from foldrl.settings import CollectConfig

    with tempfile.TemporaryDirectory() as tmp:
        cfg = parse_config(CollectConfig(), [f"--out={tmp}/ds", "--env.backend=sapien", f"--env.resolution={resolution}",
                                             f"--size={folds}", f"--workers={workers}", "--progress=false",
                                             "--sheet_transitions=0"])
        t = time.perf_counter()
        collect(cfg)
        seconds = time.perf_counter() - t
        return folds * 3600 / seconds, FoldDataset.open(f"{tmp}/ds").status_counts()


def random_fold_statuses(name: str, resolution: int, folds: int, seed: int) -> dict:
    """``folds`` random folds of one env with variant ``name``, a soft reset every 5 folds (as
    ``recipes/collect.py``): how many came back with each fold status, and the seconds per fold."""
    from collections import Counter

    from envs import FoldStatus, ResetMode
    from foldrl.agent.policies import RandomFoldPolicy

    _, cloth_kw, env_kw = VARIANTS[name]
    env = make_env("sapien", resolution=resolution, cloth=ClothConfig(**cloth_kw), seed=seed,
                   default_reset=ResetMode.SOFT, max_folds=5, **env_kw)
    td = env.reset()
    t = time.perf_counter()
    # TorchRL's rollout resets the env (a soft reset) whenever an episode of 5 folds ends
    rollout = env.rollout(folds, RandomFoldPolicy(seed=seed), tensordict=td, auto_reset=False,
                          break_when_any_done=False)
    seconds = time.perf_counter() - t
    statuses = Counter(FoldStatus(int(s)).name for s in rollout["next", "fold_status"].reshape(-1))
    env.close()
    return {"statuses": dict(statuses), "seconds_per_fold": seconds / folds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default=",".join(LEVERS),
                        help=f"comma-separated, from {sorted(VARIANTS)}")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--parallel", type=int, default=0, help="also time random collection on this many workers against one")
    parser.add_argument("--collect_folds", type=int, default=20, help="folds of each --parallel collection")
    parser.add_argument("--profile", action="store_true", help="also split the solver's time by kernel")
    parser.add_argument("--random_folds", type=int, default=0,
                        help="also this many random folds per variant from soft resets: fold statuses (SIM_UNSTABLE...)")
    parser.add_argument("--seed", type=int, default=7, help="seed of the random folds")
    args = parser.parse_args()
    names = [v for v in args.variants.split(",") if v]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variants {bad}; choose from {sorted(VARIANTS)}")
    if args.random_folds < 0:
        raise SystemExit(f"--random_folds must be >= 0, got {args.random_folds}")
    torch.set_num_threads(1)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; one thread per env; "
          f"{args.resolution} px; programs {', '.join(PROGRAMS)} (5 folds) from flat resets")
    reference = _ideal_masks(args.resolution) if names else {}
    rows = []
    for name in names:
        r = run_variant(name, args.resolution, reference)
        rows.append((name, r))
        each = ", ".join(f"{t:.2f}" for t in r["folds"])
        print(f"  {name}: {r['median']:.2f} s/fold median, {r['mean']:.2f} mean (folds in order: {each})", flush=True)
    base = dict(rows).get("default")
    if rows:
        print_table(rows, base)
    if args.profile:
        spent = kernel_profile(args.resolution)
        total = sum(t for t, _ in spent.values())
        print()
        print(f"solver time by task, double triangle (2 folds), kernels launched one by one: {total:.1f} s of kernels")
        print()
        print("| task | share | launches |")
        print("|---|---|---|")
        for group, (t, n) in sorted(spent.items(), key=lambda kv: -kv[1][0]):
            print(f"| {group} | {100 * t / total:.0f}% | {n} |")
    if args.random_folds > 0:
        print()
        print(f"random folds, a soft reset every 5, {args.random_folds} per variant, seed {args.seed}, one env:")
        print()
        print("| variant | fold statuses | s/fold (with the soft resets) |")
        print("|---|---|---|")
        for name in names:
            r = random_fold_statuses(name, args.resolution, args.random_folds, args.seed)
            counts = ", ".join(f"{k} {v}" for k, v in sorted(r["statuses"].items(), key=lambda kv: -kv[1]))
            print(f"| {name} | {counts} | {r['seconds_per_fold']:.2f} |", flush=True)
    if args.parallel:
        folds = args.collect_folds
        one, one_status = collection_rate(1, args.resolution, folds)
        many, many_status = collection_rate(args.parallel, args.resolution, folds)
        print()
        print(f"random collection ({folds} folds, a soft reset every 5, seed 0), {args.parallel} workers against 1,"
              " starting them included:")
        print()
        print("| workers | folds per hour | 300 folds take | vs 1 worker | fold statuses |")
        print("|---|---|---|---|---|")
        for n, rate, status in ((1, one, one_status), (args.parallel, many, many_status)):
            counts = ", ".join(f"{k} {v}" for k, v in sorted(status.items(), key=lambda kv: -kv[1]))
            print(f"| {n} | {rate:.0f} | {300 * 60 / rate:.1f} min | {rate / one:.2f}x | {counts} |")


def print_table(rows: list[tuple[str, dict]], base: dict | None) -> None:
    print()
    print("| variant | change | s/fold (median) | mean | max | vs default | cloth carried | settle | IK | robot | render |"
          " IoU vs analytic (tri / dbl straight / dbl tri) | peak stretch while carried (same) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        s = r["split"]
        ratio = f"{r['median'] / base['median']:.2f}x" if base else "-"
        iou = " / ".join(f"{r['iou'][p]:.2f}" for p in PROGRAMS)
        peak = " / ".join(f"{r['stretch'][p]:.2f}" for p in PROGRAMS)
        print(f"| {name} | {VARIANTS[name][0]} | {r['median']:.2f} | {r['mean']:.2f} | {r['max']:.2f} | {ratio} | {s['cloth']:.2f} |"
              f" {s['settle']:.2f} | {s['ik']:.3f} | {s['robot']:.3f} | {s['render']:.3f} | {iou} | {peak} |")


if __name__ == "__main__":
    main()
