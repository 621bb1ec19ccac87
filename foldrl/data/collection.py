"""Random data collection into a :class:`~foldrl.data.dataset.FoldDataset`, resumable.

The data comes in episodes of ``soft_reset_every`` folds, each starting with the config's
``reset`` (the paper's soft reset, or the evaluation's jittered flat start for data from states
like the goals' start). Episode ``e`` is transitions ``e * soft_reset_every`` onward, and the env and
the random policy are seeded for it alone (:func:`episode_seed`: the settings' seed and ``e``; a
simulator's soft reset drops the towel from the flat, so it does not depend on the episode before).
So a dataset does not depend on how many workers collected it, nor on where it was interrupted.

With ``workers`` > 1 whole episodes run on worker processes, each with its own env
(:mod:`foldrl.env_workers`), and are written in episode order. TorchRL's ``Collector`` over a
``ParallelEnv`` is not used for this: it resets and seeds each worker's env itself (one seed per
worker, episodes resetting when they end), so the data would depend on the worker count.

Every transition is committed to disk before the next is written. With one worker, Ctrl-C or
SIGTERM stops after the fold in progress (a second signal stops at once), and a kill or a crash
loses at most that fold. With more, a signal or a kill stops the workers at once and loses the
episodes under way (one per worker). Running the same command again continues where it stopped.
An episode cut short is finished on resume: a simulator remakes its committed folds from the
episode's seed, not writing them again (a warning names any that came out different), and a real
robot, which cannot remake them, resets and makes the rest.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from envs.camera import CameraModel
from envs.pictures import draw_fold_arrow, image_sheet, save_png, upscale
from foldrl.agent.policies import RandomFoldPolicy
from foldrl.config import check_output_folder
from foldrl.data.dataset import RECORD_KEYS, FoldDataset, describe_differences, transition_checksums
from foldrl.env_workers import env_pool, interruptible, worker_env
from foldrl.interrupts import StepBoundary
from foldrl.settings import CollectConfig

__all__ = ["collect", "CollectResult", "save_transition_sheet", "episode_seed", "COLLECT_RESETS"]

COLLECT_RESETS = ("soft", "flat_jittered")  # the resets random collection may use


@dataclass
class CollectResult:
    path: Path
    transitions: int
    collected_now: int
    seconds: float
    complete: bool


def episode_seed(seed: int, episode: int) -> int:
    """The seed of episode ``episode`` of a collection with seed ``seed``: the env's and the random policy's."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class _Episodes:
    """Runs episodes of one collection: picklable, so worker processes build their env and policy from it."""

    def __init__(self, cfg: CollectConfig) -> None:
        self.cfg = cfg
        self._policy = None

    def make_env(self):
        from envs import ResetMode

        cfg = self.cfg
        return cfg.env.make(default_reset=ResetMode.parse(cfg.reset), max_folds=cfg.soft_reset_every, seed=cfg.seed)

    def run(self, env, episode: int, folds: int, committed: int = 0):
        """Yield episode ``episode``'s transitions from its ``committed``-th to its ``folds``-th. Those
        before are remade first on a simulator (they follow from the seed), not on a real robot."""
        from envs import reset_request

        if self._policy is None:
            self._policy = RandomFoldPolicy(self.cfg.grid.make(), centre_bias=self.cfg.centre_bias, seed=0)
        s = episode_seed(self.cfg.seed, episode)
        env.set_seed(s)
        self._policy.generator.manual_seed(s)
        remake = committed if env.saves_state else 0
        td = env.reset(reset_request(self.cfg.reset))
        for k in range(folds - committed + remake):
            transition = env.step(self._policy(td))
            td = transition["next"]
            yield k < remake, transition.select(*RECORD_KEYS, strict=True)


def _worker_episode(task) -> tuple[int, list]:
    episodes, episode, folds, committed = task
    return episode, [(remade, t) for remade, t in episodes.run(worker_env(), episode, folds, committed)]


def _worker_physics() -> dict:
    return worker_env().physical_settings()


def _on_disk(answer) -> dict:
    """An answer as stored on disk (JSON types)."""
    return json.loads(json.dumps(answer))


def _warn_if_physics_changed(dataset: FoldDataset, physics: dict) -> None:
    """A resumed dataset whose earlier session ran other physics (e.g. the simulator's defaults changed in
    between) is still appended to -- the settings that name the dataset match -- but the user is told
    which parameters differ; every session's physics is in ``metadata.json``."""
    earlier = [s["physics"] for s in dataset.metadata["sessions"] if "physics" in s]
    if not earlier:
        return
    last = earlier[-1]
    if last == physics:
        return
    diff = describe_differences(last, physics)
    warnings.warn(
        f"the dataset at {dataset.path} was collected so far with other physical settings than this env's:\n  "
        + "\n  ".join(diff)
        + "\nthe new transitions are appended; metadata.json records each session's settings",
        stacklevel=3,
    )


@contextlib.contextmanager
def _exclusive(path: Path):
    """One collecting process per dataset (parallel sweep runs sharing it wait for each other)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def collect(cfg: CollectConfig) -> CollectResult:
    if cfg.size < 1 or cfg.soft_reset_every < 1 or cfg.workers < 1:
        raise ValueError(
            f"size, soft_reset_every and workers must be >= 1, got {cfg.size}, {cfg.soft_reset_every}, {cfg.workers}"
        )
    if cfg.reset not in COLLECT_RESETS:
        raise ValueError(f"collect.reset must be one of {', '.join(COLLECT_RESETS)}, got {cfg.reset!r}")
    cfg.env.check_workers(cfg.workers, "--workers")
    cfg.env.check()
    cfg.grid.make()  # raises on bad bins
    out = Path(cfg.output_dir())
    check_output_folder(out)
    with _exclusive(out.parent / f".{out.name}.lock"):
        return _collect(cfg)


def _collect(cfg: CollectConfig) -> CollectResult:
    dataset = FoldDataset.open_or_create(cfg.output_dir(), cfg.dataset_settings())
    start = time.time()
    done_before = len(dataset)
    if dataset.complete:
        return CollectResult(dataset.path, len(dataset), 0, 0.0, True)
    per = cfg.soft_reset_every
    # (episode, its folds, those already on disk): the first may have been cut short by an interrupt
    tasks = [(e, min(per, dataset.size - e * per), max(0, done_before - e * per))
             for e in range(done_before // per, math.ceil(dataset.size / per))]
    episodes = _Episodes(cfg)
    bar = None
    differ = []

    def keep(episode: int, k: int, remade: bool, transition) -> None:
        if not remade:
            dataset.append(transition.unsqueeze(0))
            bar.update()
            return
        stored = dataset.storage[episode * per + k]["checksum"]
        if not torch.equal(transition_checksums(transition.unsqueeze(0).cpu())[0], stored):
            differ.append(episode * per + k)

    def begin(physics: dict) -> None:
        nonlocal bar
        physics = _on_disk(physics)
        _warn_if_physics_changed(dataset, physics)
        dataset.begin_session(seed=cfg.seed, workers=cfg.workers, seeding="episode", physics=physics)
        bar = tqdm(total=dataset.size, initial=done_before, desc=f"collecting {dataset.path}", unit="fold",
                   disable=not cfg.progress)

    try:
        if cfg.workers == 1:
            env = episodes.make_env()
            try:
                begin(env.physical_settings())
                with StepBoundary() as boundary:
                    for episode, folds, committed in tasks:
                        for k, (remade, transition) in enumerate(episodes.run(env, episode, folds, committed)):
                            keep(episode, k, remade, transition)
                            boundary.check()
            finally:
                env.close()
        else:
            jobs = [(episodes, e, folds, committed) for e, folds, committed in tasks]
            with env_pool(min(cfg.workers, len(jobs)), episodes.make_env) as pool, StepBoundary() as boundary:
                begin(pool.apply(_worker_physics))
                for episode, transitions in interruptible(pool.imap(_worker_episode, jobs), boundary):
                    for k, (remade, transition) in enumerate(transitions):
                        keep(episode, k, remade, transition)
    finally:
        if bar is not None:
            bar.close()
            dataset.end_session()
    if differ:
        warnings.warn(
            f"resuming {dataset.path}: the simulator remade the committed transitions {differ} differently from "
            "the stored ones (another machine or other software?); the stored ones are kept, and the rest of "
            "their episode continues from the remade state",
            stacklevel=2,
        )
    if cfg.sheet_transitions:
        camera = CameraModel(resolution=cfg.env.resolution, workspace_size=cfg.env.workspace_size)
        save_transition_sheet(dataset, dataset.path / "transitions.png", cfg.sheet_transitions, camera)
    return CollectResult(dataset.path, len(dataset), len(dataset) - done_before, time.time() - start, dataset.complete)


def save_transition_sheet(dataset: FoldDataset, path, count: int, camera) -> Path:
    """Picture of the first ``count`` transitions: before (fold drawn as an arrow) and after."""
    images, titles = [], []
    for i in range(min(count, len(dataset))):
        t = dataset[i]
        row, col, angle, dist = t["action"].tolist()
        images.append(draw_fold_arrow(upscale(t["pixels"].numpy()), camera, row, col, angle, dist))
        images.append(upscale(t["next", "pixels"].numpy()))
        titles += [f"#{i} fold {np.degrees(angle):.0f} deg {dist * 100:.1f} cm", f"#{i} after"]
    return save_png(path, image_sheet(images, titles, columns=4))
