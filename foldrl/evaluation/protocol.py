"""The evaluation protocol: every goal of the library, ``trials`` trials from the standard start.

Per goal: the goal image comes from its fold program on the exact flat start; each trial resets
with ``ResetMode.FLAT_JITTERED`` (flat, centred up to the env's small random rotation/offset) and
runs the policy for up to ``max_folds`` folds (default 5: every library goal needs at most 4),
stopping at success (the env's calibrated measure). Recorded: successes, the IoU after every
fold, and the frames and folds of each trial (for GIFs).

Each trial is seeded on its own (:func:`trial_seed`: the evaluation seed, the goal, the trial's
index), so trial k of a goal starts from the same jittered towel for every method, in any subset of
goals, and the results do not depend on how many worker processes run the trials
(``workers``: whole trials on other processes, each with its own env).

With a ``journal`` (a JSON-lines file), every finished trial is written as it ends; a rerun with
the same settings replays the journal and runs only the trials it lacks, giving the results an
uninterrupted run would have given.

Policies: anything that writes ``action`` from a fold-env tensordict -- the greedy Q policy, the
random data-collection policy, or :class:`OracleProgramPolicy`, which replays the goal's own fold
program (the upper bound) or, given a grid, that program snapped to the grid (the grid oracle: the
upper bound of a learned policy on that grid).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import zlib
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
from foldrl.env_workers import env_pool, interruptible, worker_env
from foldrl.interrupts import StepBoundary

__all__ = ["OracleProgramPolicy", "snap_fold", "GoalEvaluation", "TrialJournal", "goal_images", "evaluate_policy",
           "evaluate_policies", "run_trial", "trial_seed", "STARTS",
           "images_fingerprint", "policy_fingerprint", "pad_iou_curves", "results_table"]


def snap_fold(fold: Fold, grid: ActionGrid, can_pick=None) -> Fold:
    """The fold of ``grid`` nearest ``fold``: the angle rounded to the nearest rotation bin, then the
    distance to the nearest of the grid's distances with the crease kept (``Fold.with_distance``) whose
    pick ``can_pick`` (a predicate on the snapped fold) accepts. A distance longer than the fold's moves
    the pick away from the crease, past the towel's edge for a fold from near it, where no learned policy
    can pick; with no distance accepted, or no ``can_pick``, the nearest."""
    step = 2 * math.pi / grid.rotations
    angle = (round(fold.angle / step) % grid.rotations) * step
    nearest = sorted(grid.distances.tolist(), key=lambda d: abs(d - fold.distance))
    snapped = [Fold(fold.pick, angle, fold.distance).with_distance(d) for d in nearest]
    if can_pick is None:
        return snapped[0]
    return next((f for f in snapped if can_pick(f)), snapped[0])


class OracleProgramPolicy(TensorDictModuleBase):
    """Replays a goal's fold program (fold k at the k-th step after reset, then repeats the last), placed
    on the towel as the episode's first observation shows it, as ``run_program`` does (in workspace
    coordinates when that observation shows no flat towel).

    With ``grid`` it is the *grid oracle*: each fold snapped to that grid (:func:`snap_fold`) and its
    pick moved to the nearest pixel of the bin's rotated/scaled canvas, so every action is one that a
    learned policy on the grid can choose (``GridGeometry.bins_of`` / ``action_of``): the honest upper
    bound of a learned policy on that grid. A snapped pick must lie on the towel of the episode's first
    observation, as a learned policy's picks lie on the fabric."""

    in_keys = ["fold_count", "fabric_mask"]
    out_keys = ["action"]

    def __init__(self, env: FoldEnv, goal: str, grid: ActionGrid | None = None) -> None:
        super().__init__()
        self.env, self.goal = env, get_goal(goal)
        self.geometry = None if grid is None else GridGeometry(grid, env.camera.resolution)
        self.actions: list = []

    def _action(self, fold: Fold, mask: np.ndarray) -> torch.Tensor:
        if self.geometry is None:
            return fold_to_action(self.env, fold)

        def on_towel(f: Fold) -> bool:
            row, col = (round(float(v)) for v in fold_to_action(self.env, f)[:2])
            return 0 <= row < mask.shape[0] and 0 <= col < mask.shape[1] and bool(mask[row, col])

        snapped = snap_fold(fold, self.geometry.grid, on_towel)
        rot, scale, row, col, _ = self.geometry.bins_of(fold_to_action(self.env, snapped))
        return self.geometry.action_of(rot, scale, row, col)[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = int(tensordict["fold_count"].reshape(-1)[0])
        if k == 0 or not self.actions:  # a new episode: place the program on the towel where it lies
            mask = tensordict["fabric_mask"].reshape(tensordict["fabric_mask"].shape[-2:]).cpu().numpy()
            folds, _ = place_program(self.env, self.goal, mask)
            self.actions = [self._action(f, mask) for f in folds]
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
    """A short digest of what a policy is: its class, parameters and buffers (a random generator is
    seeded per trial, so its state is not part of it)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(type(policy).__name__.encode())
    for key, value in policy.state_dict().items() if hasattr(policy, "state_dict") else ():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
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


STARTS = "trial_seed"  # how trials are seeded (:func:`trial_seed`), recorded with journals and curve results


def trial_seed(seed: int, goal: str, trial: int) -> int:
    """The seed of one trial: its jittered start and the policy's random choices in it. A function of
    the evaluation seed, the goal's name and the trial's index alone, so that a trial is the same
    whatever else is evaluated, in whatever order, on however many workers."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(goal.encode()), int(trial)]).generate_state(1)[0])


def goal_images(env: FoldEnv, goals=None) -> dict[str, np.ndarray]:
    """Each goal's image from its fold program on the exact flat start (made once, shared by every
    method evaluated on ``env``: on the physical backend each program costs real folds)."""
    return {name: make_goal(env, name).pixels for name in list(goals or GOALS)}


def evaluate_policy(env: FoldEnv, make_policy, *, label: str = "", journal: TrialJournal | None = None,
                    **kwargs) -> dict[str, GoalEvaluation]:
    """One policy under the protocol: :func:`evaluate_policies` with ``{label: make_policy}``."""
    journals = None if journal is None else {label: journal}
    return evaluate_policies(env, {label: make_policy}, journals=journals, **kwargs)[label]


def evaluate_policies(
    env: FoldEnv,
    policies: dict,
    *,
    goals=None,
    trials: int = 10,
    max_folds: int = 5,
    seed: int = 0,
    keep_frames: int = 1,
    progress: bool = True,
    goals_pixels: dict[str, np.ndarray] | None = None,
    journals: dict[str, TrialJournal] | None = None,
    workers: int = 1,
    env_factory=None,
) -> dict[str, dict[str, GoalEvaluation]]:
    """Every trial of every policy: ``policies`` maps a method's name to ``make_policy(goal, env)`` ->
    a policy module (so the oracle can know its goal), built afresh for each trial.
    ``goals_pixels``: the goal images from :func:`goal_images`, made here when not given.
    ``journals``: per method, where finished trials are kept and read back on a rerun.
    ``workers`` > 1 runs whole trials in that many processes, each with its own env from the
    picklable ``env_factory()``; every trial is seeded by :func:`trial_seed`, so the results are the
    same for any number of workers."""
    if trials < 1 or max_folds < 1:
        raise ValueError(f"trials and max_folds must be >= 1, got {trials!r} and {max_folds!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    if workers > 1 and env_factory is None:
        raise ValueError(f"workers={workers} needs an env_factory: each worker builds its own env")
    names = list(goals or GOALS)
    if goals_pixels is None:
        goals_pixels = goal_images(env, names)
    missing = [n for n in names if n not in goals_pixels]
    if missing:
        raise ValueError(f"no goal image given for goal(s) {missing}")
    journals = journals or {}
    finished: dict[tuple[str, str, int], tuple[dict, list | None]] = {}
    todo = []
    for method in policies:
        journal = journals.get(method)
        for name in names:
            for trial in range(trials):
                entry = journal.get(name, trial) if journal is not None else None
                if entry is None:
                    todo.append((method, name, trial))
                else:
                    finished[(method, name, trial)] = (entry, journal.frames(name, trial) if trial < keep_frames else None)
    label = ", ".join(policies)
    bar = tqdm(total=len(policies) * len(names) * trials, initial=len(finished), desc=f"evaluating {label}".strip(),
               disable=not progress)

    def keep(method: str, entry: dict, frames) -> None:
        if method in journals:
            journals[method].record(entry, frames)
        finished[(method, entry["goal"], entry["trial"])] = (entry, frames)
        bar.update()

    try:
        if workers == 1 or not todo:
            # one boundary over the whole loop: a signal between two trials (where a process started with
            # SIGINT ignored would otherwise lose it) ends the run at the next trial's start
            with StepBoundary() as boundary:
                for method, name, trial in todo:
                    boundary.check()
                    entry, frames = run_trial(env, policies[method], name, goals_pixels[name], trial, seed, max_folds,
                                              trial < keep_frames, boundary)
                    keep(method, entry, frames)
        else:
            _run_in_workers(todo, policies, goals_pixels, seed, max_folds, keep_frames, workers, env_factory, keep)
    finally:
        bar.close()
    results = {}
    for method in policies:
        results[method] = {}
        for name in names:
            ev = GoalEvaluation(name, goals_pixels[name])
            for trial in range(trials):
                entry, frames = finished[(method, name, trial)]
                if frames is not None:
                    ev.frames.append(frames)
                ev.successes.append(bool(entry["success"]))
                ev.iou.append([float(v) for v in entry["iou"]])
                ev.folds_used.append(len(entry["iou"]) - 1)
            results[method][name] = ev
    return results


def run_trial(env: FoldEnv, make_policy, goal: str, goal_pixels: np.ndarray, trial: int, seed: int, max_folds: int,
              keep: bool, boundary: StepBoundary | None = None) -> tuple[dict, list[np.ndarray] | None]:
    """Trial ``trial`` of ``goal`` from a jittered flat start: the env and the policy's random generator
    (if it has one) seeded by :func:`trial_seed`, so that the trial does not depend on what the env did
    before. Returns the journal entry (success, IoU at the start and after each fold) and the frames
    when ``keep``. A signal caught by ``boundary`` ends it after the fold under way (not kept)."""
    s = trial_seed(seed, goal, trial)
    env.set_seed(s)
    policy = make_policy(goal, env)
    generator = getattr(policy, "generator", None)
    if isinstance(generator, torch.Generator):
        generator.manual_seed(s)
    td = env.reset(reset_request(ResetMode.FLAT_JITTERED, goal_pixels))
    if boundary is not None:
        boundary.check()
    ious, frames, success = [float(td["iou"])], [], False
    for _ in range(max_folds):
        td = policy(td)
        if keep:
            row, col, angle, dist = td["action"].tolist()
            frames.append(draw_fold_arrow(upscale(td["pixels"].numpy()), env.camera, row, col, angle, dist))
        td = env.step(td)["next"]
        if boundary is not None:
            boundary.check()
        ious.append(float(td["iou"]))
        if bool(td["success"]):
            success = True
            break
    if keep:
        frames.append(upscale(td["pixels"].numpy()))
    return {"goal": goal, "trial": trial, "success": success, "iou": ious}, frames if keep else None


def _worker_trial(task) -> tuple[str, dict, list | None]:
    method, make_policy, goal, goal_pixels, trial, seed, max_folds, keep = task
    entry, frames = run_trial(worker_env(), make_policy, goal, goal_pixels, trial, seed, max_folds, keep)
    return method, entry, frames


def _run_in_workers(todo, policies, goals_pixels, seed, max_folds, keep_frames, workers, env_factory, keep) -> None:
    """``todo``'s trials on ``workers`` processes (:func:`foldrl.env_workers.env_pool`), each result kept
    as it arrives. On an interrupt or a worker's error the workers are stopped; their unfinished
    trials are not kept. SIGINT and SIGTERM are caught as on one process (:class:`StepBoundary`), also
    where the process started with SIGINT ignored (a shell's background job)."""
    for method in dict.fromkeys(m for m, _, _ in todo):
        try:
            pickle.dumps(policies[method])
        except Exception as e:
            raise ValueError(f"--eval.workers={workers} runs trials in other processes, and the policy {method!r} "
                             f"cannot be sent there ({e}); use --eval.workers=1") from None
    tasks = [(m, policies[m], g, goals_pixels[g], t, seed, max_folds, t < keep_frames) for m, g, t in todo]
    with env_pool(min(workers, len(tasks)), env_factory) as pool, StepBoundary() as boundary:
        for method, entry, frames in interruptible(pool.imap_unordered(_worker_trial, tasks), boundary):
            keep(method, entry, frames)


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
