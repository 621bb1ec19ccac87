"""Learning curves: the policies that training kept along the way (``TrainConfig.snapshots``), each
evaluated under the protocol, beside the baselines, as a table and a plot of successes against steps.

``run_learning_curve(cfg)`` evaluates every snapshot ``<run>/snapshots/step_<k>.pt`` of each training
run in ``cfg.runs`` on the same goal images and trial seed, and the baselines once. Each result is
written as it finishes (``<out>/<run>/step_<k>.json``, ``<out>/baselines/<name>.json``), so an
interrupted curve resumes where it stopped and a longer training run only adds its new snapshots.
The finished trials of an evaluation under way are journalled beside its results
(``<out>/<run>/trials/``, ``<out>/trials/`` for the baselines), so that runs of one method in one
curve never share a journal; runs are told apart by their folder's name, which must differ.
Each result records how its trials were seeded (``starts``); a folder holding results of the earlier
seeding (one random stream through all trials) is refused new ones, so a curve never mixes the two.
The goal images are made once and kept in ``<out>/goal_images.npz`` (on the physical backend every
goal costs real folds), refused when the env settings differ.

Beside the trials, each snapshot gets a diagnostic that costs no fold: on the exact flat start, where
its Q ranks the grid oracle's first fold (the goal's program snapped to the policy's own grid) among
every bin and fabric pixel (``oracle_rank``: the fraction of choices it values higher; 0 means the
greedy policy would make the oracle's fold), and a picture of its Q-maps at that fold and at its own
greedy fold (``<out>/<run>/qmaps_step_<k>.png``). A second one, ``goal_discrimination``, reads the
training data: over fixed dataset transitions, the greedy Q for the goal the taken fold made against
the greedy Q for another dataset observation as the goal (nearly one fold never makes a random
observation, so a Q that tells goals apart keeps the second far below the first).
Both pick diagnostics also say where the greedy first fold's pick lies from the grid oracle's,
along the fold and across it (a pick moved along the fold moves the crease by as much). The
second one, ``grid_goal_diagnostic``, asks the same with the grid oracle's own result as the goal
(``grid_goal_images``: a goal that the grid can make exactly): a pick that is off only for the
goal's image is the net's nearest match to a goal its grid cannot make, not imprecision. Results
that lack it get it (one run of each grid oracle's program, no trial).

Outputs: ``curve.csv`` (one row per run, step and goal), ``curve.md`` and ``curve.png``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch

from envs import FoldStatus, ResetMode, reset_request
from envs.camera import CameraModel
from envs.goals import PAPER_GOALS, get_goal
from envs.pictures import draw_fold_arrow, image_sheet, save_png, upscale
from foldrl.agent.action_grid import TRAIN_GRID
from foldrl.agent.checkpoints import load_checkpoint
from foldrl.agent.compute import check_device
from foldrl.agent.policies import GreedyFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.agent.training import ACT_COMPUTE_CHOICES, load_q
from foldrl.config import check_output_folder, config_to_dict
from foldrl.evaluation.comparison import (
    BASELINES,
    baseline_policies,
    check_eval,
    eval_env,
    evaluate_methods,
    greedy_policy,
    named_goals,
)
from foldrl.evaluation.protocol import STARTS, GoalEvaluation, OracleProgramPolicy, goal_images
from foldrl.settings import CurveConfig, EvalConfig

__all__ = ["CurveConfig", "run_learning_curve", "oracle_rank", "goal_discrimination", "grid_goal_images",
           "pick_offsets_px", "snapshot_steps"]


def snapshot_steps(run: Path) -> dict[int, Path]:
    """The snapshots a training run kept: ``{step: path}``."""
    found = {}
    for path in (Path(run) / "snapshots").glob("step_*.pt"):
        try:
            found[int(path.stem.split("_", 1)[1])] = path
        except ValueError:
            continue
    return dict(sorted(found.items()))


def oracle_rank(q: PixelQ, env, goal: str, goal_pixels: np.ndarray) -> tuple[dict, np.ndarray]:
    """Where ``q`` ranks the grid oracle's first fold of ``goal`` on the exact flat start: its Q, the
    greedy Q, and the fraction of valid (bin, pixel) choices valued above it; both bins, and the greedy
    pick's offset along the fold and across it (cm, :func:`pick_offsets_px`) from the pick of the grid
    oracle's fold in the greedy bin (``reference_fold``, counted from 1; its first fold if none is); and a
    picture row: the start with the oracle's fold, Q over the oracle's bin, Q over the greedy bin with
    its fold, the goal."""
    from foldrl.evaluation.reporting import heatmap_overlay

    td = env.reset(reset_request(ResetMode.FLAT, goal_pixels))
    program = OracleProgramPolicy(env, goal, q.grid)
    oracle = program(td.clone())["action"]
    rot, scale, row, col, _ = q.geometry.bins_of(oracle[None])
    with q.evaluating():
        q_maps, valid = q.read_maps(q(td.select(*q.in_keys)))
        greedy = GreedyFoldPolicy(q)(td.clone())
    values = torch.cat([m[v] for m, v in zip(q_maps, valid)])
    value = float(q_maps[int(scale)][0, int(rot), int(row), int(col)])
    g_rot, g_scale = int(greedy["rotation_index"]), int(greedy["scale_index"])
    pixels = td["pixels"].numpy()

    def bin_map(r: int, j: int) -> np.ndarray:
        chosen = torch.where(valid[j][:1, r : r + 1], q_maps[j][:1, r : r + 1], torch.nan)
        return q.geometry.unwarp(chosen, torch.tensor([r]), j)[0, 0].numpy()

    def arrow(image, action):
        return draw_fold_arrow(upscale(image), env.camera, *[float(v) for v in action.tolist()])

    row_images = [arrow(pixels, oracle), arrow(heatmap_overlay(pixels, bin_map(int(rot), int(scale))), oracle),
                  arrow(heatmap_overlay(pixels, bin_map(g_rot, g_scale)), greedy["action"]), upscale(goal_pixels)]
    # the reference fold: the grid oracle's fold of the greedy bin (a goal of several folds may begin with
    # any of them, e.g. either corner of the double inward), the nearest if several; else its first
    folds = torch.stack(program.actions)
    offsets = pick_offsets_px(greedy["action"][None].expand(len(folds), -1), folds)
    bins = [[int(r), int(j)] for r, j in zip(*q.geometry.bins_of(folds)[:2])]
    same = [k for k, b in enumerate(bins) if b == [g_rot, g_scale]]
    ref = min(same, key=lambda k: float(offsets[k].norm())) if same else 0
    along, across = (100 * env.camera.pixel_size * offsets[ref]).tolist()
    return {
        "oracle_q": value,
        "greedy_q": float(greedy["q_value"]),
        "oracle_rank": float((values > value).float().mean()),
        "oracle_bin": [int(rot), int(scale)],
        "greedy_bin": [g_rot, g_scale],
        "greedy_fold": _fold_text(q.grid, (g_rot, g_scale)),
        "reference_fold": ref + 1,
        "reference_bin": bins[ref],
        "greedy_along_cm": along,
        "greedy_across_cm": across,
    }, row_images


def grid_goal_images(env, goals: list[str], grid) -> dict[str, np.ndarray]:
    """Each goal's grid oracle (its program snapped to ``grid``) run from the exact flat start: the
    image it ends with, a goal that the grid's own folds make. A fold that is not ``OK`` is an error
    naming the goal (its image would show a failed fold)."""
    images = {}
    for goal in goals:
        td = env.reset(reset_request(ResetMode.FLAT))
        policy = OracleProgramPolicy(env, goal, grid)
        for k in range(len(get_goal(goal).folds)):
            td = env.step(policy(td))["next"]
            status = FoldStatus(int(td["fold_status"]))
            if status != FoldStatus.OK:
                raise ValueError(f"goal {goal!r}: the grid oracle's fold {k + 1} from the flat start came out {status.name}")
        images[goal] = td["pixels"].numpy()
    return images


def pick_offsets_px(picks: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Where ``picks`` (row, col) lie from each fold's pick (``actions``), in image pixels: ``[N, 2]``,
    along the fold's direction (positive: further along, so the crease moves as far past the fold's)
    and across it (positive: to the right of the direction, as seen in the image)."""
    angle = actions[:, 2].double()  # the camera's convention (envs.camera): direction (-sin, cos) in (row, col)
    along = torch.stack([-torch.sin(angle), torch.cos(angle)], 1)
    right = torch.stack([torch.cos(angle), torch.sin(angle)], 1)
    move = picks[:, :2].double() - actions[:, :2].double()
    return torch.stack([(move * along).sum(1), (move * right).sum(1)], 1)


def crease_shift_px(picks: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """How far (image pixels) moving each taken fold's pick (``actions[:, :2]``, row and col) to ``picks``
    moves its crease: the part of the move along the fold's direction (a fold of the same angle and
    distance from a pick moved along the crease has the same crease)."""
    return pick_offsets_px(picks, actions)[:, 0].abs()


def goal_discrimination(q: PixelQ, dataset_path: str | Path, n: int = 40, seed: int = 0, near_px: float = 2.0,
                        crease_m: float = 0.01) -> dict:
    """Over ``n`` fixed usable transitions of the dataset (chosen by ``seed``): the mean of the greedy
    Q with the goal the taken fold made (``max_q_reached``), of Q at the taken fold with that goal
    (``q_taken_reached``) and of the greedy Q with another, random dataset observation as the goal
    (``max_q_random``); and ``overrated``, the share of transitions whose random-goal greedy Q is at
    least its reached-goal greedy Q; and how often the greedy fold for the goal the taken fold made is
    that fold: the same bin (``greedy_taken_bin``), and also a pick within ``near_px`` image pixels
    (``greedy_taken_fold``, hindsight accuracy on the training data). A pick moved along the crease
    folds alike on a flat towel, one moved along the fold moves the crease by as much: so also the
    same bin with the pick within ``crease_m`` of the taken one along the fold (``greedy_taken_crease``)
    and, over the same-bin transitions, the median of that shift (``crease_shift_cm``; None if none)."""
    from foldrl.agent.qfunction import observation_input
    from foldrl.data.dataset import FoldDataset

    dataset = FoldDataset.open_many(dataset_path)
    usable = dataset.usable()
    gen = torch.Generator().manual_seed(seed)
    pick = usable[torch.randperm(len(usable), generator=gen)[:n]]
    other = usable[torch.randint(len(usable), (len(pick),), generator=gen)]
    td = dataset.storage[pick].clone()
    random_goals = dataset.storage[other]["pixels"]
    with q.evaluating():
        td.set("goal_pixels", td["next", "pixels"])
        reached, _ = q.greedy(td)
        rot, scale, row, col, _ = q.geometry.bins_of(td["action"])
        taken = q.values_at(observation_input(td["pixels"], td["goal_pixels"]), rot, scale, row, col)
        td.set("goal_pixels", random_goals)
        random, _ = q.greedy(td)
    same_bin = (reached.rot == rot) & (reached.scale == scale)
    greedy_pick = q.geometry.action_of(reached.rot, reached.scale, reached.row, reached.col)[:, :2]
    near = (greedy_pick - td["action"][:, :2]).norm(dim=1) <= near_px
    env = dataset.metadata["settings"]["env"]
    camera = CameraModel(resolution=env["resolution"], workspace_size=env["workspace_size"])
    along_m = crease_shift_px(greedy_pick, td["action"]) * camera.pixel_size
    shifts = along_m[same_bin]
    return {"transitions": len(pick), "max_q_reached": float(reached.value.mean()),
            "q_taken_reached": float(taken.mean()), "max_q_random": float(random.value.mean()),
            "overrated": float((random.value >= reached.value).float().mean()),
            "greedy_taken_bin": float(same_bin.float().mean()), "greedy_taken_fold": float((same_bin & near).float().mean()),
            "greedy_taken_crease": float((same_bin & (along_m <= crease_m)).float().mean()),
            "crease_shift_cm": float(100 * shifts.median()) if len(shifts) else None}


def _fold_text(grid, rot_scale) -> str:
    r, j = rot_scale
    return f"{360.0 * r / grid.rotations:g} deg, {100 * float(grid.distances[j]):.1f} cm"


def _counts(res: dict[str, GoalEvaluation]) -> dict[str, int]:
    return {g: ev.success_count for g, ev in res.items()}


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def _goal_file(out: Path, grid) -> Path:
    return out / ("goal_images.npz" if grid is None else "grid_goal_images.npz")


def _saved_goal_images(cfg: CurveConfig, goals: list[str], out: Path, grid=None) -> dict[str, np.ndarray] | None:
    """The goal images kept under ``out`` (with ``grid``: its grid oracle's, :func:`grid_goal_images`;
    None if none yet); an error if they belong to other settings."""
    path = _goal_file(out, grid)
    if not path.exists():
        return None
    saved = np.load(path)
    if str(saved["settings"]) != _goal_settings(cfg, goals, grid):
        raise ValueError(f"{path} holds the goal images of other settings; use another --out")
    return {g: saved[g] for g in goals}


def _goal_settings(cfg: CurveConfig, goals: list[str], grid=None) -> str:
    settings = {"env": config_to_dict(cfg.env), "goals": goals}
    return json.dumps(settings if grid is None else {**settings, "grid": grid.as_dict()}, sort_keys=True)


def _goal_images(env, cfg: CurveConfig, goals: list[str], out: Path, grid=None) -> dict[str, np.ndarray]:
    saved = _saved_goal_images(cfg, goals, out, grid)
    if saved is not None:
        return saved
    images = goal_images(env, goals) if grid is None else grid_goal_images(env, goals, grid)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(_goal_file(out, grid), settings=np.array(_goal_settings(cfg, goals, grid)), **images)
    return images


def _diagnose(q: PixelQ, env, cfg: CurveConfig, goals: list[str], images: dict, out: Path, run: Path, step: int) -> dict:
    """The pick diagnostics of one snapshot, with the goals' images and with its grid oracle's own
    results as the goals, and the picture of its Q-maps (``qmaps_step_<k>.png``)."""
    grid_images = _goal_images(env, cfg, goals, out, q.grid)
    ranks, grid_ranks, rows, titles = {}, {}, [], []
    for g in goals:
        ranks[g], pictures = oracle_rank(q, env, g, images[g])
        grid_ranks[g], _ = oracle_rank(q, env, g, grid_images[g])
        rows += pictures
        titles += [f"{g}: start, grid oracle's fold", f"Q at {_fold_text(q.grid, ranks[g]['oracle_bin'])} "
                   f"(rank {ranks[g]['oracle_rank']:.3f})", f"Q at greedy {_fold_text(q.grid, ranks[g]['greedy_bin'])}",
                   "goal"]
    save_png(out / run.name / f"qmaps_step_{step}.png", image_sheet(rows, titles, columns=4))
    return {"diagnostic": ranks, "grid_goal_diagnostic": grid_ranks}


def _refuse_other_starts(out: Path) -> None:
    """New points join a curve only if its earlier ones were seeded the same way (``STARTS``)."""
    for path in sorted(out.glob("*/step_*.json")) + sorted(out.glob("baselines/*.json")):
        if json.loads(path.read_text()).get("starts") != STARTS:
            raise ValueError(f"{path} was evaluated with the earlier trial starts (one random stream through all "
                             f"trials, not seeded per trial); evaluate into another --out")


def _dataset_of(snapshot: Path) -> str:
    """The dataset a snapshot was trained on, as its checkpoint records it."""
    return load_checkpoint(snapshot)["meta"]["dataset"]


def _validate(cfg: CurveConfig) -> tuple[list[Path], list[str]]:
    if not cfg.runs and not cfg.baselines:
        raise ValueError("--runs=DIR[,DIR...] is required (training folders with snapshots/), or --baselines alone")
    check_output_folder(cfg.out, "--out")
    runs = [Path(r) for r in cfg.runs]
    names = [run.name for run in runs]
    clash = sorted({n for n in names if names.count(n) > 1} | ({"baselines", "trials"} & set(names)))
    if clash:  # each run's results live in <out>/<its folder's name>/
        raise ValueError(f"--runs: run folders named {clash} would share results in --out "
                         "(each needs its own name, not 'baselines' or 'trials')")
    for run in runs:
        if not snapshot_steps(run):
            raise ValueError(f"{run} holds no snapshots/step_<k>.pt (train with --train.snapshots=500,1000,...)")
    goals = list(named_goals(cfg.eval.goals)) or list(PAPER_GOALS)
    for g in goals:
        get_goal(g)
    unknown = [b for b in cfg.baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f"--baselines: unknown {unknown}; choose from {list(BASELINES)}")
    if cfg.eval.trials < 1 or cfg.eval.max_folds < 1:
        raise ValueError(f"trials and max_folds must be >= 1, got {cfg.eval.trials} and {cfg.eval.max_folds}")
    if cfg.compute not in ACT_COMPUTE_CHOICES:
        raise ValueError(f"--compute must be one of {ACT_COMPUTE_CHOICES}, got {cfg.compute!r}")
    check_device(cfg.device)
    check_eval(cfg.eval, cfg.env)
    return runs, goals


def _has_pick_diagnostics(result: dict, goals: list[str]) -> bool:
    return all("reference_bin" in result.get(key, {}).get(g, {}) for key in ("diagnostic", "grid_goal_diagnostic") for g in goals)


def run_learning_curve(cfg: CurveConfig) -> list[dict]:
    runs, goals = _validate(cfg)
    out = Path(cfg.out)
    # what is still to evaluate, found before the env starts (on the physical backend a start and the
    # goal images cost real time): nothing new only redraws the curve
    chosen = [(run, step, path) for run in runs for step, path in snapshot_steps(run).items() if not cfg.steps or step in cfg.steps]
    for run, step, path in chosen:  # the data-side diagnostic costs no fold: added to results that lack it
        result = out / run.name / f"step_{step}.json"
        if result.exists() and "greedy_taken_crease" not in (saved := json.loads(result.read_text())).get("goal_discrimination", {}):
            q = load_q(path, cfg.compute, cfg.device)
            _write_json(result, {**saved, "goal_discrimination": goal_discrimination(q, _dataset_of(path))})
    snapshots = [(run, step, path) for run, step, path in chosen if not (out / run.name / f"step_{step}.json").exists()]
    # results without the grid-goal diagnostic get both pick diagnostics again (a run of each grid
    # oracle's program once, no trial)
    stale = [(run, step, path) for run, step, path in chosen if (out / run.name / f"step_{step}.json").exists()
             and not _has_pick_diagnostics(json.loads((out / run.name / f"step_{step}.json").read_text()), goals)]
    baselines = [name for name in cfg.baselines if not (out / "baselines" / f"{name}.json").exists()]
    if not snapshots and not baselines and not stale:
        _saved_goal_images(cfg, goals, out)  # other settings are refused here too
        return write_curve(out, goals)
    if snapshots or baselines:  # new trials; the pick diagnostics alone run no trial
        _refuse_other_starts(out)
    env = eval_env(cfg.env, cfg.eval)
    try:
        images = _goal_images(env, cfg, goals, out)
        eval_cfg = EvalConfig(**{**config_to_dict(cfg.eval), "goals": tuple(goals)})

        def evaluate(name, make, journal_dir):
            return evaluate_methods(env, {name: make}, eval_cfg, goals_pixels=images, journal_dir=journal_dir,
                                    env_cfg=cfg.env)[name]

        def snapshot_q(path: Path) -> PixelQ:
            q = load_q(path, cfg.compute, cfg.device)
            if q.geometry.resolution != cfg.env.resolution:
                raise ValueError(f"{path} was trained at {q.geometry.resolution} px; set --env.resolution={q.geometry.resolution}")
            return q

        for run, step, path in stale:
            result = out / run.name / f"step_{step}.json"
            q = snapshot_q(path)
            _write_json(result, {**json.loads(result.read_text()), **_diagnose(q, env, cfg, goals, images, out, run, step)})
        grid = None
        for run, step, path in snapshots:
            q = snapshot_q(path)
            grid = q.grid
            method = "scaled" if q.scaled else "noscale"
            res = evaluate(f"{method} step {step}", greedy_policy(q), out / run.name / "trials")
            _write_json(out / run.name / f"step_{step}.json", {"run": str(run), "method": method, "step": step,
                                                               "trials": cfg.eval.trials, "starts": STARTS,
                                                               "successes": _counts(res),
                                                               **_diagnose(q, env, cfg, goals, images, out, run, step),
                                                               "goal_discrimination": goal_discrimination(q, _dataset_of(path))})
        for name in baselines:
            if grid is None:  # the first run's grid; without runs, the training grid (8 x 3)
                grid = load_q(next(iter(snapshot_steps(runs[0]).values())), cfg.compute).grid if runs else TRAIN_GRID
            make = baseline_policies(grid, cfg.centre_bias, (name,))[name]
            _write_json(out / "baselines" / f"{name}.json",
                        {"method": name, "trials": cfg.eval.trials, "starts": STARTS, "successes": _counts(evaluate(name, make, out / "trials"))})
    finally:
        env.close()
    return write_curve(out, goals)


def _load_results(out: Path) -> tuple[list[dict], list[dict]]:
    points = [json.loads(p.read_text()) for p in sorted(out.glob("*/step_*.json"))]
    points.sort(key=lambda r: (r["run"], r["step"]))
    baselines = [json.loads(p.read_text()) for p in sorted((out / "baselines").glob("*.json"))]
    return points, baselines


def _discrimination_text(point: dict) -> str:
    d = point.get("goal_discrimination")
    return "-" if d is None else f"{d['max_q_reached']:.2f} / {d['max_q_random']:.2f}"


def _hindsight_text(point: dict) -> str:
    d = point.get("goal_discrimination", {})
    if "greedy_taken_crease" not in d:
        return "-"
    shift = "-" if d["crease_shift_cm"] is None else f"{d['crease_shift_cm']:.1f} cm"
    return f"{d['greedy_taken_bin']:.2f} / {d['greedy_taken_crease']:.2f} / {d['greedy_taken_fold']:.2f} ({shift})"


def _offsets_text(point: dict, goal: str) -> str:
    def cell(d: dict | None) -> str:
        if d is None or "reference_bin" not in d:
            return "-"
        if d["greedy_bin"] != d["reference_bin"]:
            return d["greedy_fold"]
        fold = "" if d["reference_fold"] == 1 else f"fold {d['reference_fold']}: "
        return f"{fold}{d['greedy_along_cm']:+.1f} / {d['greedy_across_cm']:+.1f}"

    return f"{cell(point['diagnostic'].get(goal))} · {cell(point.get('grid_goal_diagnostic', {}).get(goal))}"


def write_curve(out: Path, goals: list[str]) -> list[dict]:
    """``curve.csv``, ``curve.md`` and ``curve.png`` from the results under ``out``."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points, baselines = _load_results(out)
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "method", "step", "goal", "successes", "trials", "oracle_rank"])
        for r in points:
            for g in goals:
                w.writerow([r["run"], r["method"], r["step"], g, r["successes"].get(g, ""), r["trials"],
                            f"{r['diagnostic'][g]['oracle_rank']:.4f}"])
        for b in baselines:
            for g in goals:
                w.writerow(["", b["method"], "", g, b["successes"].get(g, ""), b["trials"], ""])
    lines = ["| run | step | " + " | ".join(goals) + " | all | oracle fold's rank (median) | greedy Q: made goal / random goal "
             "| greedy = taken: bin / crease within 1 cm / pick within 2 px (median crease shift) |", "|---|---|" + "---|" * (len(goals) + 4)]
    for r in points:
        total = sum(r["successes"].get(g, 0) for g in goals)
        rank = np.median([r["diagnostic"][g]["oracle_rank"] for g in goals])
        lines.append(f"| {r['method']} ({Path(r['run']).name}) | {r['step']} | "
                     + " | ".join(f"{r['successes'].get(g, 0)}/{r['trials']}" for g in goals)
                     + f" | {total}/{r['trials'] * len(goals)} | {rank:.3f} | {_discrimination_text(r)} | {_hindsight_text(r)} |")
    for b in baselines:
        total = sum(b["successes"].get(g, 0) for g in goals)
        lines.append(f"| {b['method']} | - | " + " | ".join(f"{b['successes'].get(g, 0)}/{b['trials']}" for g in goals)
                     + f" | {total}/{b['trials'] * len(goals)} | - | - | - |")
    lines += ["", "The greedy first fold on the exact flat start against the grid oracle's folds: where the greedy "
              "bin is that of one of the grid oracle's folds (its first unless named), the greedy pick's offset from "
              "that fold's pick along the fold / across it (cm; along > 0: the crease lies that far past the grid "
              "oracle's), else the greedy fold; first with the goal's image, after the dot with the grid oracle's "
              "own result as the goal (a goal the grid makes).", "",
              "| run | step | " + " | ".join(goals) + " |", "|---|---|" + "---|" * len(goals)]
    for r in points:
        lines.append(f"| {r['method']} ({Path(r['run']).name}) | {r['step']} | "
                     + " | ".join(_offsets_text(r, g) for g in goals) + " |")
    (out / "curve.md").write_text("\n".join(lines) + "\n")

    fig, (ax, ax_rank) = plt.subplots(1, 2, figsize=(10, 3.8))
    by_run: dict[str, list[dict]] = {}
    for r in points:
        by_run.setdefault(r["run"], []).append(r)
    for run, rs in by_run.items():
        steps = [r["step"] for r in rs]
        label = f"{rs[0]['method']} ({Path(run).name})"
        ax.plot(steps, [sum(r["successes"].get(g, 0) for g in goals) for r in rs], "o-", label=label)
        ax_rank.plot(steps, [np.median([r["diagnostic"][g]["oracle_rank"] for g in goals]) for r in rs], "o-", label=label)
    for b, style in zip(baselines, ("--", ":", "-.")):
        ax.axhline(sum(b["successes"].get(g, 0) for g in goals), ls=style, color="grey", label=b["method"])
    steps = sorted({r["step"] for r in points})
    for axis in (ax, ax_rank):
        axis.set_xscale("log")
        if steps:
            axis.set_xticks(steps, [str(k) for k in steps], rotation=45)  # slanted: close steps do not overlap
            axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    trials = (points or baselines or [{"trials": 1}])[0]["trials"]
    ax.set_ylim(-0.5, trials * len(goals) + 0.5)
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("training steps")
    ax.set_ylabel(f"successes of {trials * len(goals)} ({len(goals)} goals x {trials} trials)")
    ax.legend(fontsize=7)
    ax_rank.set_ylim(0, 1)
    ax_rank.set_xlabel("training steps")
    ax_rank.set_ylabel("share of choices Q ranks above\nthe grid oracle's fold (median over goals)")
    ax_rank.set_title("0: the greedy policy makes the grid oracle's first fold", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=110)
    plt.close(fig)
    return points
