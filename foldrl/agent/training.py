"""Offline training of the pixel-wise DQN on a fold dataset, with exact resume.

Adam (lr 1e-4), batch 10, gamma 0.5, Huber loss (the paper); hindsight relabelling and rigid-shift
augmentation as replay-buffer transforms; the target network copied from the online one every
``target_update`` steps (TorchRL ``HardUpdate``; the paper does not give an interval); early stop
once the mean loss over the last ``early_stop_window`` steps is below ``early_stop_loss`` (paper:
0.05, reached after ~20k steps), else stop at ``steps``; the step at which the paper's 0.05 rule
fires is recorded either way (``paper_stop_step``). ``snapshots`` keeps the policy of chosen steps
beside the checkpoint, for learning curves.

Checkpoints (``<out>/checkpoint.pt``, atomically replaced every ``checkpoint_every`` steps and at
the end) hold the online and target parameters, the optimiser, every random generator and the
step, so a resumed run continues with exactly the losses the uninterrupted run would have had.
Metrics go to ``<out>/losses.csv`` (the resume-exact record the loss curve is drawn from) and to
the TorchRL logger ``logger`` names (:mod:`foldrl.run_logger`: wandb, offline by default; csv;
tensorboard; none).
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel
from torchrl.objectives import HardUpdate
from tqdm.auto import tqdm

from foldrl.agent.action_grid import ActionGrid
from foldrl.agent.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from foldrl.agent.compute import COMPUTE_CHOICES, ComputePath, check_device, choose_compute
from foldrl.agent.models import FoldFCN, FoldFCNEnsemble, check_dilation
from foldrl.agent.objectives import FoldDQNLoss
from foldrl.agent.qfunction import PixelQ
from foldrl.agent.relabel import HindsightGoals, RandomMirror, RandomRigidShift, check_hindsight
from foldrl.config import check_output_folder, config_to_dict
from foldrl.data.dataset import DAMAGED_CHOICES, FoldDataset, check_coverage_power
from foldrl.evaluation.reporting import plot_loss_curve
from foldrl.interrupts import StepBoundary
from foldrl.run_logger import check_logger, make_logger
from foldrl.settings import TrainConfig

__all__ = ["TrainConfig", "TrainResult", "average_policies", "check_train_config", "train", "build_q", "load_q", "load_mean_q"]

METHODS = ("scaled", "noscale")
PAPER_EARLY_STOP_LOSS = 0.05  # the paper's rule; the step where it would have fired is recorded whatever early_stop_loss says


@dataclass
class TrainResult:
    out: Path
    steps: int
    stopped_early: bool
    final_loss: float
    seconds: float


def build_q(method: str, grid: ActionGrid, resolution: int, fast: bool = True, dilation: int = 1) -> PixelQ:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    scaled = method == "scaled"
    net = FoldFCN(out_channels=1 if scaled else len(grid.scales), dilation=dilation)
    return PixelQ(net, grid, resolution, scaled=scaled, fast=fast)


def _network(meta: dict) -> dict:
    """The network's shape beyond method and grid, as a checkpoint records it: a dilation changes no
    weight's shape, so it must be read from here, never guessed from the weights (checkpoints
    written before it existed hold the paper's network)."""
    return {"dilation": 1, **meta.get("network", {})}


ACT_COMPUTE_CHOICES = ("checkpoint", *COMPUTE_CHOICES)


def load_q(checkpoint: str | Path, compute: str = "checkpoint", device: str = "cpu") -> PixelQ:
    """The trained online Q of a checkpoint (its grid and resolution are stored with it), on ``device``,
    run on the compute path ``compute``: ``checkpoint``, the path it trained with (so that an
    evaluation gives the same table on any CPU), or a choice of :func:`~foldrl.agent.compute.choose_compute`."""
    if compute not in ACT_COMPUTE_CHOICES:
        raise ValueError(f"compute must be one of {ACT_COMPUTE_CHOICES}, got {compute!r}")
    dev = check_device(device)
    state = load_checkpoint(checkpoint)
    meta = state["meta"]
    if compute == "checkpoint":
        compute = meta.get("compute") if meta.get("compute") in COMPUTE_CHOICES else "fp32"
    fast = choose_compute(compute, dev).fast
    q = build_q(meta["method"], ActionGrid(**meta["grid"]), meta["resolution"], fast=fast, **_network(meta))
    _load_parameters(q, state["q"], checkpoint)
    return q.to(dev)


def load_mean_q(checkpoints: list[str | Path], compute: str = "checkpoint", device: str = "cpu") -> PixelQ:
    """The online Q of one checkpoint (:func:`load_q`), or of several as one: the mean of their Q-maps
    (:class:`~foldrl.agent.models.FoldFCNEnsemble`), e.g. runs of one recipe trained with other
    seeds. They must share the method, training grid, resolution, network and compute path; their
    data and seeds may differ. Anything else is refused by name before any work."""
    paths = [Path(p) for p in checkpoints]
    if not paths:
        raise ValueError("no checkpoint given")
    qs = [load_q(p, compute, device) for p in paths]
    if len(qs) == 1:
        return qs[0]

    def shape(q: PixelQ) -> dict:
        return {"method": "scaled" if q.scaled else "noscale", "grid": q.grid, "resolution": q.geometry.resolution,
                "dilation": q.net.dilation, "compute path": "bf16" if q.fast else "fp32"}

    _refuse_unlike(paths, [shape(q) for q in qs], lambda key: "; choose one with --compute" if key == "compute path" else "")
    net = FoldFCNEnsemble([q.net for q in qs])  # the members' weights are on the device already
    return PixelQ(net, qs[0].grid, qs[0].geometry.resolution, scaled=qs[0].scaled, fast=qs[0].fast)


def _refuse_unlike(paths: list[Path], records: list[dict], advice) -> None:
    """Refuse the first record (one dict per path) that differs from the first path's, naming the path,
    the key and both values, then ``advice(key)``."""
    for path, record in zip(paths[1:], records[1:]):
        for key, value in record.items():
            if value != records[0][key]:
                raise ValueError(f"{path}: its {key} {value!r} differs from {paths[0]}'s {records[0][key]!r}{advice(key)}")


def _training_run(meta: dict) -> dict:
    """What policies must share for their weights to be averaged: the network's shape and meaning
    (method, grid, resolution, network) and the training run they come from (its data and its seed)."""
    return {**{key: meta.get(key) for key in ("method", "grid", "resolution", "dataset")},
            "network": _network(meta), "seed": meta.get("config", {}).get("seed")}


def average_policies(paths: list[str | Path]) -> dict:
    """One policy whose network weights are the mean of those of ``paths`` (snapshots or checkpoints of
    one training run), as stochastic weight averaging does (Izmailov et al., 2018; torch's
    ``AveragedModel``): a mean of points along one run lies in the same basin and smooths the choices
    that the single snapshots make differently. Returned as a snapshot (``meta``, ``q``, ``step``: the
    latest), its ``meta`` naming the averaged files and steps. Policies of other networks, data or
    training seeds are refused by name: their weights do not average into a working network."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two policies, got {[str(p) for p in paths]}")
    states = [load_checkpoint(p) for p in paths]
    first = states[0]["meta"]
    _refuse_unlike(paths, [_training_run(state["meta"]) for state in states],
                   lambda key: "; average the snapshots of one training run")
    q = build_q(first["method"], ActionGrid(**first["grid"]), first["resolution"], fast=False, **_network(first))
    averaged = AveragedModel(q, use_buffers=True)
    for path, state in zip(paths, states):
        _load_parameters(q, state["q"], path)
        averaged.update_parameters(q)
    steps = [int(state["step"]) for state in states]
    meta = {**first, "averaged": [{"policy": str(p), "step": k} for p, k in zip(paths, steps)]}
    return {"meta": meta, "q": averaged.module.state_dict(), "step": max(steps)}


def _load_parameters(module: torch.nn.Module, params: dict, path) -> None:
    try:
        module.load_state_dict(params)
    except RuntimeError as err:
        first = (str(err).strip().splitlines() or ["-"])[0]
        raise CheckpointError(f"{path}: its parameters do not fit this version's network ({first}); "
                              "train it again with this version") from None


def check_train_config(cfg: TrainConfig) -> None:
    """Refuse training settings that are wrong whatever the dataset, before any work starts (the
    experiment calls it before collecting)."""
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; choose from {METHODS}")
    if cfg.batch_size < 1 or cfg.steps < 1 or cfg.target_update < 1 or cfg.checkpoint_every < 1:
        raise ValueError(
            f"steps, batch_size, target_update and checkpoint_every must be >= 1, got {cfg.steps}, {cfg.batch_size}, "
            f"{cfg.target_update}, {cfg.checkpoint_every}"
        )
    if not cfg.cql_weight >= 0 or not cfg.cql_temperature > 0:
        raise ValueError(f"cql_weight must be >= 0 and cql_temperature > 0, got {cfg.cql_weight!r} and {cfg.cql_temperature!r}")
    check_coverage_power(cfg.coverage_power)
    check_hindsight(cfg.her_ratio, cfg.her_future)
    check_dilation(cfg.dilation)
    if cfg.damaged not in DAMAGED_CHOICES:
        raise ValueError(f"damaged must be one of {DAMAGED_CHOICES}, got {cfg.damaged!r}")
    if cfg.compute not in COMPUTE_CHOICES:
        raise ValueError(f"compute must be one of {COMPUTE_CHOICES}, got {cfg.compute!r}")
    check_device(cfg.device)
    check_logger(cfg.logger)
    check_output_folder(cfg.out)


def train(cfg: TrainConfig, logger=None) -> TrainResult:
    """Train (or resume) offline. ``logger``: a TorchRL logger to log into (an experiment's); by
    default its own, of the kind ``cfg.logger`` names."""
    if not cfg.dataset:
        raise ValueError("TrainConfig.dataset is required: the directory of a collected fold dataset")
    check_train_config(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dataset = FoldDataset.open_many(cfg.dataset, damaged=cfg.damaged)
    if len(dataset.skipped):
        print(f"warning: leaving out {len(dataset.skipped)} damaged transitions of {cfg.dataset}: "
              f"{dataset.skipped.tolist()[:20]}", file=sys.stderr)
    if len(dataset) < 2:
        raise ValueError(f"the dataset at {cfg.dataset} holds {len(dataset)} transitions; training needs at least 2")
    settings = dataset.metadata["settings"]
    grid = ActionGrid(**settings["grid"])
    # built here, before any output exists: it refuses an odd number of rotation bins by value
    mirror = RandomMirror(grid.rotations, p=0.5, seed=cfg.seed + 4) if cfg.augment_mirror else None
    if not 0 <= cfg.cql_other_bins < grid.rotations * len(grid.scales):
        raise ValueError(f"cql_other_bins must be in [0, {grid.rotations * len(grid.scales) - 1}] for the dataset's "
                         f"{grid.rotations}x{len(grid.scales)} grid, got {cfg.cql_other_bins!r}")
    later = dataset.later_folds() if cfg.her_future > 0 else None
    if later is not None and not later[dataset.usable()].any():  # only usable transitions are sampled
        raise ValueError(f"--her_future={cfg.her_future} needs episodes of two or more folds; every episode of "
                         f"{cfg.dataset} ends after one")
    resolution = int(settings["env"]["resolution"])
    pixel_size = float(settings["env"]["workspace_size"]) / resolution
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"

    device = check_device(cfg.device)
    resumed = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if resumed is not None and cfg.compute == "auto" and resumed["meta"].get("compute") in ("fp32", "bf16"):
        compute = ComputePath(resumed["meta"]["compute"], "kept from the checkpoint being resumed")
    else:
        compute = choose_compute(cfg.compute, device)
    torch.manual_seed(cfg.seed)
    network = {"dilation": cfg.dilation}
    q = build_q(cfg.method, grid, resolution, fast=compute.fast, **network).to(device)
    loss_module = FoldDQNLoss(q, gamma=cfg.gamma, cql_weight=cfg.cql_weight, cql_temperature=cfg.cql_temperature,
                              cql_other_bins=cfg.cql_other_bins)
    updater = HardUpdate(loss_module, value_network_update_interval=cfg.target_update)
    optimiser = torch.optim.Adam(loss_module.parameters(), lr=cfg.lr)
    her = HindsightGoals(dataset.storage, ratio=cfg.her_ratio, seed=cfg.seed + 1, future=cfg.her_future, later=later)
    augment = RandomRigidShift(cfg.augment_rotation_deg, cfg.augment_shift_m / pixel_size, seed=cfg.seed + 2)
    sampling = torch.Generator().manual_seed(cfg.seed + 3)
    buffer = dataset.sampler_buffer(cfg.batch_size, coverage_power=cfg.coverage_power, generator=sampling)
    buffer.append_transform(her)
    if mirror is not None:
        buffer.append_transform(mirror)
    buffer.append_transform(augment)
    meta = {"method": cfg.method, "grid": grid.as_dict(), "resolution": resolution, "network": network,
            "dataset": str(cfg.dataset), "dataset_settings": settings, "config": config_to_dict(cfg), "compute": compute.name, "device": str(device)}

    step, recent, stopped_early, paper_stop_step = 0, deque(maxlen=cfg.early_stop_window), False, None
    if resumed is not None:
        state = resumed
        if state["meta"]["method"] != cfg.method or state["meta"]["dataset_settings"] != settings:
            raise ValueError(f"{ckpt_path} belongs to another method or dataset; use another --out")
        if (held := _network(state["meta"])) != network:
            raise ValueError(f"{ckpt_path} holds a network with dilation {held['dilation']}, "
                             f"not --dilation={cfg.dilation}; use another --out")
        _load_parameters(loss_module, state["loss_module"], ckpt_path)
        optimiser.load_state_dict(state["optimiser"])
        updater.counter = state["updater_counter"]
        torch.set_rng_state(state["rng"]["torch"])
        her.generator.set_state(state["rng"]["her"])
        augment.generator.set_state(state["rng"]["augment"])
        if mirror is not None and "mirror" in state["rng"]:
            mirror.generator.set_state(state["rng"]["mirror"])
        if "sampling" in state["rng"]:  # absent from checkpoints written before coverage sampling existed
            sampling.set_state(state["rng"]["sampling"])
        step, recent = state["step"], deque(state["recent"], maxlen=cfg.early_stop_window)
        paper_stop_step = state.get("paper_stop_step")
        # a run that stopped early stays stopped only under a rule that still fires: resumed with a
        # lower --early_stop_loss (0: never) it trains on to --steps
        stopped_early = bool(state.get("stopped_early", False)) and len(recent) == cfg.early_stop_window \
            and sum(recent) / len(recent) < cfg.early_stop_loss

    def save() -> None:
        save_checkpoint(
            {
                "meta": meta,
                "q": loss_module.export_q().state_dict(),
                "loss_module": loss_module.state_dict(),
                "optimiser": optimiser.state_dict(),
                "updater_counter": updater.counter,
                "rng": {"torch": torch.get_rng_state(), "her": her.generator.get_state(), "augment": augment.generator.get_state(),
                        "sampling": sampling.get_state(), **({"mirror": mirror.generator.get_state()} if mirror else {})},
                "step": step,
                "recent": list(recent),
                "stopped_early": stopped_early,
                "paper_stop_step": paper_stop_step,
            },
            ckpt_path,
        )

    def snapshot() -> None:
        (out / "snapshots").mkdir(exist_ok=True)
        save_checkpoint({"meta": meta, "q": loss_module.export_q().state_dict(), "step": step}, out / "snapshots" / f"step_{step}.pt")

    own_logger = logger is None
    if own_logger:
        logger = make_logger(cfg.logger, out, f"train_{cfg.method}", cfg.wandb_project,
                             {**config_to_dict(cfg), "dataset_settings": settings})
    csv_path = out / "losses.csv"
    header = "step,loss,q_taken,target,used\n"
    if step == 0 or not csv_path.exists():
        csv_path.write_text(header)
    else:  # drop rows logged after the checkpoint we resume from: they are recomputed, identically
        rows = csv_path.read_text().splitlines(keepends=True)[1:]
        csv_path.write_text(header + "".join(r for r in rows if r.strip() and int(r.split(",", 1)[0]) <= step))
    losses_csv = csv_path.open("a", buffering=1)  # line-buffered: each step is on disk as it ends
    start, done_before = time.time(), step
    bar = tqdm(total=cfg.steps, initial=step, desc=f"training {cfg.method}", unit="step", disable=not cfg.progress)
    whole = True  # False while a step is half done: a save then would not match any step
    try:
        with StepBoundary() as boundary:
            while step < cfg.steps and not stopped_early:
                whole = False
                # sampled, relabelled and augmented on the CPU (a batch is a few MB), then on the device
                batch = buffer.sample().to(device)
                metrics = loss_module(batch)
                optimiser.zero_grad()
                metrics["loss"].backward()
                optimiser.step()
                updater.step()
                step += 1
                metrics = metrics.detach()
                value = float(metrics["td_loss"])  # the paper's early-stop rule reads the TD loss
                recent.append(value)
                losses_csv.write(f"{step},{value:.6g},{float(metrics['q_taken']):.6g},{float(metrics['target']):.6g},{float(metrics['used']):.3g}\n")
                if step % 10 == 0:
                    if logger is not None:
                        logger.log_metrics({f"train/{k}": float(v) for k, v in metrics.items()}
                                           | {"train/mean_loss": sum(recent) / len(recent)}, step=step)
                    bar.set_postfix(loss=f"{sum(recent) / len(recent):.4f}")
                bar.update()
                full = len(recent) == cfg.early_stop_window
                if full and paper_stop_step is None and sum(recent) / len(recent) < PAPER_EARLY_STOP_LOSS:
                    paper_stop_step = step
                if full and sum(recent) / len(recent) < cfg.early_stop_loss:
                    stopped_early = True
                if step in cfg.snapshots:
                    snapshot()
                whole = True
                if step % cfg.checkpoint_every == 0:
                    losses_csv.flush()
                    save()
                boundary.check()  # Ctrl-C / SIGTERM: stop here, after a whole step, saved below
    finally:
        bar.close()
        losses_csv.close()
        if whole:
            save()
        if own_logger and logger is not None:
            logger.close()
    plot_loss_curve(csv_path, out / "loss_curve.png")
    (out / "train_summary.json").write_text(
        json.dumps({"steps": step, "stopped_early": stopped_early, "final_mean_loss": sum(recent) / max(1, len(recent)),
                    "paper_stop_step": paper_stop_step, "compute": compute.name, "compute_reason": compute.reason,
                    "device": str(device),
                    "seconds_this_session": time.time() - start, "steps_this_session": step - done_before}, indent=2)
    )
    return TrainResult(out, step, stopped_early, sum(recent) / max(1, len(recent)), time.time() - start)
