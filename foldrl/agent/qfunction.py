"""Pixel-wise goal-conditioned Q-values over the action grid, and greedy decoding.

``PixelQ`` is a TensorDict module: from ``pixels``, ``goal_pixels`` and ``fabric_mask`` it writes the
Q-maps of every bin, ``("q_maps", "scale_<j>")`` ``[..., n_rot, S_j, S_j]``, and which of their
pixels are valid picks, ``("pick_valid", "scale_<j>")``. It runs its network (the
:class:`~foldrl.agent.models.FoldFCN` TensorDict module, ``q_input`` -> ``q_heatmaps``) per bin:

* **scaled** (the paper's method): for bin (rotation i, scale j) the input is rotated and scaled
  into its canvas (:class:`~foldrl.agent.action_grid.GridGeometry`) and the network's single heatmap
  scores "fold this pixel one unit to the right". Any grid works at test time without retraining.
* **no-scale** (the ablation): the input is only rotated; the network outputs one heatmap per
  distance. It can only be evaluated at the distances it was trained with.

Picks are restricted to the fabric: a canvas pixel is valid iff it samples the fabric mask. The
greedy action is the argmax over rotations x scales x valid pixels (:func:`argmax_bins`), decoded
to a physical fold by the geometry. ``fast=True`` runs the network in channels_last with bf16
autocast on the CPU.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from foldrl.agent.action_grid import ActionGrid, GridGeometry
from foldrl.agent.models import FoldFCN

__all__ = ["PixelQ", "Greedy", "argmax_bins", "observation_input"]


def observation_input(pixels: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """uint8 ``[..., H, W, 3]`` observation and goal -> float ``[B, 6, H, W]`` in [-0.5, 0.5]."""
    x = torch.cat([pixels, goal], dim=-1).reshape(-1, *pixels.shape[-3:-1], 6)
    return x.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)


@dataclass
class Greedy:
    value: torch.Tensor  # [B]
    rot: torch.Tensor  # [B] long
    scale: torch.Tensor
    row: torch.Tensor  # transformed-canvas pixel
    col: torch.Tensor


def argmax_bins(q_maps: list[torch.Tensor], valid: list[torch.Tensor]) -> Greedy:
    """Argmax over (rotation, scale, pixel) of per-scale maps ``[B, n_rot, S_j, S_j]`` where ``valid``.

    A sample without any valid pixel gets value ``-inf`` and the centre pixel of bin (0, 0).
    """
    best_v = best_r = best_s = best_row = best_col = None
    for j, (q, ok) in enumerate(zip(q_maps, valid)):
        b, n_rot, size, _ = q.shape
        masked = torch.where(ok, q.float(), torch.full_like(q, float("-inf"), dtype=torch.float32))
        v, flat = masked.reshape(b, -1).max(dim=1)
        rot = flat // (size * size)
        row = (flat % (size * size)) // size
        col = flat % size
        if j == 0:
            best_v, best_r, best_row, best_col = v, rot, row, col
            best_s = torch.zeros_like(rot)
            empty = torch.isinf(v)
            centre = torch.full_like(row, size // 2)
            best_row = torch.where(empty, centre, best_row)
            best_col = torch.where(empty, centre, best_col)
            continue
        better = v > best_v
        best_v = torch.where(better, v, best_v)
        best_r = torch.where(better, rot, best_r)
        best_s = torch.where(better, torch.full_like(rot, j), best_s)
        best_row = torch.where(better, row, best_row)
        best_col = torch.where(better, col, best_col)
    return Greedy(best_v, best_r, best_s, best_row, best_col)


class PixelQ(TensorDictModuleBase):
    """Q-maps of one network over an action grid (scaled method or no-scale ablation)."""

    in_keys = ["pixels", "goal_pixels", "fabric_mask"]

    def __init__(self, net: FoldFCN, grid: ActionGrid, resolution: int, scaled: bool = True, fast: bool = False) -> None:
        super().__init__()
        if not isinstance(net, FoldFCN):
            raise TypeError(f"PixelQ needs a FoldFCN network, got {type(net).__name__}")
        expected = 1 if scaled else len(grid.scales)
        if net.out_channels != expected:
            raise ValueError(
                f"{'scaled' if scaled else 'no-scale'} Q needs a network with {expected} output heatmap(s), "
                f"got {net.out_channels}"
            )
        self.net = net
        self.scaled = scaled
        self.fast = fast
        self.geometry = GridGeometry(grid, resolution, scaled=scaled)
        self.out_keys = [(k, f"scale_{j}") for k in ("q_maps", "pick_valid") for j in range(len(grid.scales))]

    @property
    def grid(self) -> ActionGrid:
        return self.geometry.grid

    def with_grid(self, grid: ActionGrid) -> "PixelQ":
        """The same network over another grid (test-time resolution); the no-scale ablation only
        at the distances it was trained with."""
        if not self.scaled and tuple(grid.distances.tolist()) != tuple(self.grid.distances.tolist()):
            raise ValueError(
                f"the no-scale ablation outputs one heatmap per trained distance {self.grid.distances.tolist()} "
                f"and cannot be evaluated at {grid.distances.tolist()}"
            )
        return PixelQ(self.net, grid, self.geometry.resolution, scaled=self.scaled, fast=self.fast)

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        """The network's heatmaps of canvases ``[B, 6, S, S]`` (fp32 out, whatever ran inside)."""
        if not self.fast:
            return self._heatmaps(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self._heatmaps(x.contiguous(memory_format=torch.channels_last)).float()

    def _heatmaps(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(TensorDict({"q_input": x}, batch_size=x.shape[:1]))["q_heatmaps"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = tensordict["pixels"]
        batch = pixels.shape[:-3]
        x = observation_input(pixels, tensordict["goal_pixels"])
        q_maps, valid = self.all_maps(x, tensordict["fabric_mask"].reshape(-1, *pixels.shape[-3:-1]))
        for j, (q, ok) in enumerate(zip(q_maps, valid)):
            tensordict.set(("q_maps", f"scale_{j}"), q.reshape(*batch, *q.shape[1:]))
            tensordict.set(("pick_valid", f"scale_{j}"), ok.reshape(*batch, *ok.shape[1:]))
        return tensordict

    def read_maps(self, tensordict: TensorDictBase) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The per-scale Q-maps and valid masks that :meth:`forward` wrote, batch flattened: ``[B, n_rot, S_j, S_j]``."""
        n = len(self.grid.scales)
        q_maps = [tensordict["q_maps", f"scale_{j}"] for j in range(n)]
        valid = [tensordict["pick_valid", f"scale_{j}"] for j in range(n)]
        return [q.reshape(-1, *q.shape[-3:]) for q in q_maps], [v.reshape(-1, *v.shape[-3:]) for v in valid]

    def maps(self, x: torch.Tensor, rot: torch.Tensor, scale: int) -> torch.Tensor:
        """Q-maps ``[B, S, S]`` of bins (rot[b], scale) for inputs ``[B, 6, R, R]``."""
        if self.scaled:
            return self._run(self.geometry.warp(x, rot, scale))[:, 0]
        return self._run(self.geometry.warp(x, rot, 0))[:, scale]

    def pick_mask(self, mask: torch.Tensor, rot: torch.Tensor, scale: int) -> torch.Tensor:
        """Fabric masks ``[B, R, R]`` -> the pickable pixels ``[B, S, S]`` of bins (rot[b], scale)'s canvases."""
        m = mask.float().reshape(-1, 1, *mask.shape[-2:])
        return self.geometry.warp(m, rot, scale if self.scaled else 0, "nearest", "zeros")[:, 0] > 0.5

    def all_maps(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Q-maps and valid-pick masks of every bin: per scale ``[B, n_rot, S_j, S_j]``."""
        b = x.shape[0]
        n_rot = self.grid.rotations
        rot = torch.arange(n_rot).repeat(b)
        xs = x.repeat_interleave(n_rot, dim=0)
        ms = mask.float().reshape(b, 1, *mask.shape[-2:]).repeat_interleave(n_rot, dim=0)
        q_maps, valid = [], []
        if self.scaled:
            for j in range(len(self.grid.scales)):
                size = self.geometry.canvas(j)
                q_maps.append(self._run(self.geometry.warp(xs, rot, j))[:, 0].reshape(b, n_rot, size, size))
                valid.append(self.geometry.warp(ms, rot, j, "nearest", "zeros")[:, 0].reshape(b, n_rot, size, size) > 0.5)
        else:
            out = self._run(self.geometry.warp(xs, rot, 0))
            ok = self.geometry.warp(ms, rot, 0, "nearest", "zeros")[:, 0] > 0.5
            size = self.geometry.canvas(0)
            for j in range(len(self.grid.scales)):
                q_maps.append(out[:, j].reshape(b, n_rot, size, size))
                valid.append(ok.reshape(b, n_rot, size, size))
        return q_maps, valid

    def maps_by_scale(self, x: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor):
        """Each sample's own bin's Q-map, one scale at a time: yields ``(j, idx, maps [len(idx), S_j, S_j])``."""
        for j in scale.unique().tolist():
            idx = (scale == j).nonzero().reshape(-1)
            yield j, idx, self.maps(x[idx], rot[idx], j).float()

    def values_at(self, x: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """Q of each sample's own bin at its canvas pixel: ``[B]`` (the loss's single pixel)."""
        out = torch.empty(x.shape[0], dtype=torch.float32, device=x.device)
        for _, idx, q in self.maps_by_scale(x, rot, scale):
            out[idx] = q[torch.arange(len(idx)), row[idx], col[idx]]
        return out

    def greedy(self, tensordict: TensorDictBase) -> tuple[Greedy, list[torch.Tensor]]:
        """The best bin and pixel per sample of ``tensordict`` (read-only: the maps go to a copy)."""
        q_maps, valid = self.read_maps(self(tensordict.select(*self.in_keys)))
        return argmax_bins(q_maps, valid), q_maps

    @contextlib.contextmanager
    def evaluating(self):
        was = self.training
        self.eval()
        try:
            with torch.no_grad():
                yield self
        finally:
            self.train(was)
