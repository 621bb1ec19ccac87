"""The evaluation protocol: every goal of the library, ``trials`` trials from the standard start.

Per goal: the goal image comes from its fold program on the exact flat start; each trial resets
with ``ResetMode.FLAT_JITTERED`` (flat, centred up to the env's small random rotation/offset) and
runs the policy for up to ``max_folds`` folds (default 5: every library goal needs at most 4),
stopping at success (the env's calibrated measure). Recorded: successes, the IoU after every
fold, and the frames and folds of each trial (for GIFs).

With a ``journal`` (a JSON-lines file), every finished trial is written as it ends, with the
state of the env's and the policy's random generators; a rerun with the same settings replays the
journal and continues with the next trial, giving the results an uninterrupted run would have given.

Policies: anything that writes ``action`` from a fold-env tensordict -- the greedy Q policy, the
random data-collection policy, or :class:`OracleProgramPolicy`, which replays the goal's own fold
program (the upper bound) or, given a grid, that program snapped to the grid (the grid oracle: the
upper bound of a learned policy on that grid).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from envs import FoldEnv, ResetMode, reset_request
from envs.goals import GOALS, Fold, fold_to_action, get_goal, make_goal, place_program
from envs.pictures import draw_fold_arrow, upscale
from foldrl.agent.action_grid import ActionGrid, GridGeometry
from foldrl.interrupts import StepBoundary

__all__ = ["OracleProgramPolicy", "snap_fold", "GoalEvaluation", "TrialJournal", "goal_images", "evaluate_policy",
           "images_fingerprint", "policy_fingerprint", "pad_iou_curves", "results_table"]


def snap_fold(fold: Fold, grid: ActionGrid) -> Fold:
    """The fold of ``grid`` nearest ``fold``: the angle rounded to the nearest rotation bin, then the
    distance to the nearest of the grid's distances with the crease kept (``Fold.with_distance``)."""
    step = 2 * math.pi / grid.rotations
    angle = (round(fold.angle / step) % grid.rotations) * step
    distances = grid.distances.tolist()
    distance = min(distances, key=lambda d: abs(d - fold.distance))
    return Fold(fold.pick, angle, fold.distance).with_distance(distance)


class OracleProgramPolicy(TensorDictModuleBase):
    """Replays a goal's fold program (fold k at the k-th step after reset, then repeats the last), placed
    on the towel as the episode's first observation shows it, as ``run_program`` does (in workspace
    coordinates when that observation shows no flat towel).

    With ``grid`` it is the *grid oracle*: each fold snapped to that grid (:func:`snap_fold`) and its
    pick moved to the nearest pixel of the bin's rotated/scaled canvas, so every action is one that a
    learned policy on the grid can choose (``GridGeometry.bins_of`` / ``action_of``): the honest upper
    bound of a learned policy on that grid."""

    in_keys = ["fold_count", "fabric_mask"]
    out_keys = ["action"]

    def __init__(self, env: FoldEnv, goal: str, grid: ActionGrid | None = None) -> None:
        super().__init__()
        self.env, self.goal = env, get_goal(goal)
        self.geometry = None if grid is None else GridGeometry(grid, env.camera.resolution)
        self.actions: list = []

    def _action(self, fold: Fold) -> torch.Tensor:
        if self.geometry is None:
            return fold_to_action(self.env, fold)
        rot, scale, row, col, _ = self.geometry.bins_of(fold_to_action(self.env, snap_fold(fold, self.geometry.grid)))
        return self.geometry.action_of(rot, scale, row, col)[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = int(tensordict["fold_count"].reshape(-1)[0])
        if k == 0 or not self.actions:  # a new episode: place the program on the towel where it lies
            mask = tensordict["fabric_mask"].reshape(tensordict["fabric_mask"].shape[-2:]).cpu().numpy()
            folds, _ = place_program(self.env, self.goal, mask)
            self.actions = [self._action(f) for f in folds]
        tensordict.set("action", self.actions[min(k, len(self.actions) - 1)].clone())
        return tensordict


@dataclass
class GoalEvaluation:
    goal: str
    goal_pixels: np.ndarray  # the goal image, from the program on the exact flat start
    successes: list[bool] = field(default_factory=list)
    iou: list[list[float]] = field(default_factory=list)  # per trial: IoU at the start and after each fold
    folds_used: list[int] = field(default_factory=list)
    frames: list[list[np.ndarray]] = field(default_factory=list)  # per trial: images with the chosen fold drawn

    @property
    def success_count(self) -> int:
        return int(sum(self.successes))


class TrialJournal:
    """The finished trials of one evaluation (one policy, its settings), one JSON line each, appended
    and flushed as each trial ends; frames of the kept trials go to ``<journal>.frames/``. A journal
    written with other ``settings`` is replaced (its results belong to another evaluation)."""

    def __init__(self, path: str | Path, settings: dict) -> None:
        self.path = Path(path)
        self.settings = json.loads(json.dumps(settings))
        self.frames_dir = self.path.with_name(self.path.name + ".frames")
        self.entries: dict[tuple[str, int], dict] = {}
        lines = self.path.read_text().splitlines() if self.path.exists() else []
        header = _json_or_none(lines[0]) if lines else None
        if header is not None and header.get("settings") == self.settings:
            for line in lines[1:]:
                entry = _json_or_none(line)  # a line cut short by a kill is the unfinished trial's
                if entry is not None:
                    self.entries[(entry["goal"], int(entry["trial"]))] = entry
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"settings": self.settings}) + "\n")
        if self.entries:  # rewrite without a torn last line, so appends start on a fresh line
            self.path.write_text("\n".join([json.dumps({"settings": self.settings})]
                                           + [json.dumps(e) for e in self.entries.values()]) + "\n")

    def get(self, goal: str, trial: int) -> dict | None:
        return self.entries.get((goal, trial))

    def frames(self, goal: str, trial: int) -> list[np.ndarray] | None:
        file = self.frames_dir / f"{goal}_{trial}.npz"
        if not file.exists():
            return None
        with np.load(file) as data:
            return [data[k] for k in sorted(data.files, key=lambda k: int(k.split("_")[1]))]

    def record(self, entry: dict, frames: list[np.ndarray] | None = None) -> None:
        if frames is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(self.frames_dir / f"{entry['goal']}_{entry['trial']}.npz",
                                **{f"frame_{i}": f for i, f in enumerate(frames)})
        with open(self.path, "a") as f:
            f.write(json.dumps(entry) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.entries[(entry["goal"], int(entry["trial"]))] = entry


def policy_fingerprint(policy) -> str:
    """A short digest of what a policy is: its class, parameters and buffers, and the state of its
    random generator (so a random policy's seed counts)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(type(policy).__name__.encode())
    for key, value in policy.state_dict().items() if hasattr(policy, "state_dict") else ():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    h.update((_generator_state(policy) or "").encode())
    return h.hexdigest()


def images_fingerprint(images: dict[str, np.ndarray]) -> str:
    h = hashlib.blake2b(digest_size=8)
    for name in sorted(images):
        h.update(name.encode())
        h.update(np.ascontiguousarray(images[name]).tobytes())
    return h.hexdigest()


def _json_or_none(line: str):
    try:
        return json.loads(line)
    except json.JSONDecodeError:
        return None


def _generator_state(policy) -> str | None:
    gen = getattr(policy, "generator", None)
    return base64.b64encode(gen.get_state().numpy().tobytes()).decode() if isinstance(gen, torch.Generator) else None


def _set_generator_state(policy, state: str | None) -> None:
    if state is not None:
        policy.generator.set_state(torch.frombuffer(bytearray(base64.b64decode(state)), dtype=torch.uint8))


def goal_images(env: FoldEnv, goals=None) -> dict[str, np.ndarray]:
    """Each goal's image from its fold program on the exact flat start (made once, shared by every
    method evaluated on ``env``: on the physical backend each program costs real folds)."""
    return {name: make_goal(env, name).pixels for name in list(goals or GOALS)}


def evaluate_policy(
    env: FoldEnv,
    make_policy,
    *,
    goals=None,
    trials: int = 10,
    max_folds: int = 5,
    seed: int = 0,
    keep_frames: int = 1,
    progress: bool = True,
    label: str = "",
    goals_pixels: dict[str, np.ndarray] | None = None,
    journal: TrialJournal | None = None,
) -> dict[str, GoalEvaluation]:
    """``make_policy(goal_name)`` -> a policy module (so the oracle can know its goal).
    ``goals_pixels``: the goal images from :func:`goal_images`, made here when not given.
    ``journal``: where finished trials are kept, and read back on a rerun (module docstring)."""
    if trials < 1 or max_folds < 1:
        raise ValueError(f"trials and max_folds must be >= 1, got {trials!r} and {max_folds!r}")
    names = list(goals or GOALS)
    if goals_pixels is None:
        goals_pixels = goal_images(env, names)
    missing = [n for n in names if n not in goals_pixels]
    if missing:
        raise ValueError(f"no goal image given for goal(s) {missing}")
    env.set_seed(seed)
    results = {}
    resume_env = None  # the env's generator after the last journalled trial, applied before the next new one
    bar = tqdm(total=len(names) * trials, desc=f"evaluating {label}".strip(), disable=not progress)
    for name in names:
        goal = goals_pixels[name]
        policy = make_policy(name)
        ev = GoalEvaluation(name, goal)
        resume_policy = None
        for trial in range(trials):
            done = journal.get(name, trial) if journal is not None else None
            if done is not None:
                frames = journal.frames(name, trial) if trial < keep_frames else None
                success, ious = bool(done["success"]), [float(v) for v in done["iou"]]
                if frames is not None:
                    ev.frames.append(frames)
                resume_env, resume_policy = done["env_rng"], done["policy_rng"]
            else:
                if resume_env is not None:
                    env.set_rng_state(resume_env)
                    resume_env = None
                if resume_policy is not None:
                    _set_generator_state(policy, resume_policy)
                    resume_policy = None
                success, ious, frames = _run_trial(env, policy, goal, max_folds, keep=trial < keep_frames)
                if frames is not None:
                    ev.frames.append(frames)
                if journal is not None:
                    journal.record({"goal": name, "trial": trial, "success": success, "iou": ious,
                                    "env_rng": env.rng_state(), "policy_rng": _generator_state(policy)}, frames)
            ev.successes.append(success)
            ev.iou.append(ious)
            ev.folds_used.append(len(ious) - 1)
            bar.update()
        results[name] = ev
    bar.close()
    return results


def _run_trial(env: FoldEnv, policy, goal: np.ndarray, max_folds: int, keep: bool):
    """One trial from a jittered flat start: (success, IoU at the start and after each fold, frames or None).
    Ctrl-C or SIGTERM ends it after the fold under way; the unfinished trial is not kept."""
    with StepBoundary() as boundary:
        return _trial(env, policy, goal, max_folds, keep, boundary)


def _trial(env: FoldEnv, policy, goal: np.ndarray, max_folds: int, keep: bool, boundary: StepBoundary):
    td = env.reset(reset_request(ResetMode.FLAT_JITTERED, goal))
    boundary.check()
    ious, frames, success = [float(td["iou"])], [], False
    for _ in range(max_folds):
        td = policy(td)
        if keep:
            row, col, angle, dist = td["action"].tolist()
            frames.append(draw_fold_arrow(upscale(td["pixels"].numpy()), env.camera, row, col, angle, dist))
        td = env.step(td)["next"]
        boundary.check()
        ious.append(float(td["iou"]))
        if bool(td["success"]):
            success = True
            break
    if keep:
        frames.append(upscale(td["pixels"].numpy()))
    return success, ious, frames if keep else None


def pad_iou_curves(curves, length: int | None = None) -> np.ndarray:
    """IoU curves of unequal length as one array ``[n, length]`` (default: the longest): a trial that
    stopped early, at success, keeps its last IoU for the folds it did not need."""
    length = length or max(len(c) for c in curves)
    return np.array([list(c) + [c[-1]] * (length - len(c)) for c in curves], dtype=float)


def results_table(methods: dict[str, dict[str, GoalEvaluation]]) -> str:
    """Markdown table: goals as rows, methods as columns, successes out of trials (missing: n/a)."""
    names = list(dict.fromkeys(g for res in methods.values() for g in res))
    lines = ["| goal | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for g in names:
        cells = []
        for res in methods.values():
            ev = res.get(g)
            cells.append(f"{ev.success_count}/{len(ev.successes)}" if ev else "n/a")
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
