"""Random data collection into a :class:`~foldrl.data.dataset.FoldDataset`, resumable.

The env resets every ``soft_reset_every`` folds (its ``max_folds`` truncation, with
``default_reset`` the config's ``reset``: the paper's soft reset, or the evaluation's jittered flat
start for data from states like the goals' start) and a TorchRL ``Collector`` drives the random policy; each batch of
transitions is committed to disk before the next fold. Interrupting (Ctrl-C, a kill, a crash)
loses at most the fold in progress; running the same command again continues where it stopped.
A resumed session draws fresh random numbers (seeded by the settings' seed and the number of
transitions already collected), starting with a soft reset.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from tqdm.auto import tqdm

from envs.camera import CameraModel
from envs.pictures import draw_fold_arrow, image_sheet, save_png, upscale
from foldrl.config import check_output_folder
from foldrl.data.dataset import FoldDataset, describe_differences
from foldrl.agent.policies import RandomFoldPolicy
from foldrl.settings import CollectConfig

__all__ = ["collect", "CollectResult", "save_transition_sheet", "parallel_envs", "COLLECT_RESETS"]

COLLECT_RESETS = ("soft", "flat_jittered")  # the resets random collection may use


@dataclass
class CollectResult:
    path: Path
    transitions: int
    collected_now: int
    seconds: float
    complete: bool


def _session_seed(seed: int, done: int) -> int:
    return int(np.random.SeedSequence([seed, done]).generate_state(1)[0])


def _make_env(cfg: CollectConfig, seed: int):
    from envs import ResetMode

    return cfg.env.make(default_reset=ResetMode.parse(cfg.reset), max_folds=cfg.soft_reset_every, seed=seed)


def parallel_envs(factories) -> ParallelEnv:
    """One worker process per factory, the parent blocking on their pipes while they step.

    With shared buffers (TorchRL's default) the parent spin-waits on the workers' done flags and
    takes a whole core from them; a fold's answer is a few images, cheap to send through a pipe.
    """
    return ParallelEnv(len(factories), list(factories), use_buffers=False)


def _on_disk(answer) -> dict:
    """An env's answer as stored on disk (a ParallelEnv answers once per worker, alike)."""
    if isinstance(answer, list):
        answer = answer[0]
    return json.loads(json.dumps(answer))


def _warn_if_physics_changed(dataset: FoldDataset, env, physics: dict) -> None:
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
    remaining = dataset.size - done_before
    if remaining <= 0:
        return CollectResult(dataset.path, len(dataset), 0, 0.0, True)
    seed = _session_seed(cfg.seed, done_before)
    if cfg.workers > 1:
        env = parallel_envs([functools.partial(_make_env, cfg, seed + i) for i in range(cfg.workers)])
    else:
        env = _make_env(cfg, seed)
    policy = RandomFoldPolicy(cfg.grid.make(), centre_bias=cfg.centre_bias, seed=seed)
    per_batch = cfg.workers
    collector = Collector(
        env, policy, frames_per_batch=per_batch, total_frames=-1, device="cpu",
        trust_policy=True, auto_register_policy_transforms=False,
    )
    physics = _on_disk(env.physical_settings())
    _warn_if_physics_changed(dataset, env, physics)
    dataset.begin_session(seed=seed, workers=cfg.workers, physics=physics)
    bar = tqdm(total=dataset.size, initial=done_before, desc=f"collecting {dataset.path}", unit="fold", disable=not cfg.progress)
    try:
        for batch in collector:
            take = min(len(dataset) + batch.numel(), dataset.size) - len(dataset)
            dataset.append(batch.reshape(-1)[:take])
            bar.update(take)
            if dataset.complete:
                break
    finally:
        bar.close()
        collector.shutdown()
        if not env.is_closed:
            env.close()
        dataset.end_session()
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
