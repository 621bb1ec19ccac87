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
autocast, on the CPU or a CUDA device. The module runs on the device of its parameters (``.to``);
``forward``, ``greedy`` and ``values_at`` take inputs on any device and give their results on the
inputs' device, so acting code (envs are on the CPU) needs no device handling.

``crop=True`` (the default) runs the network on each canvas's :class:`CanvasWindow` only: the
fabric's extent plus the network's receptive field, on its stride-8 lattice. Canvases are padded
to the diagonal and training states are mostly piles, so most of a canvas is table; the Q-values
at fabric pixels are the same (to fp32 rounding), and the map pixels outside the window are NaN,
never a valid pick. ``crop=False`` computes whole maps (for pictures).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from foldrl.agent.action_grid import ActionGrid, GridGeometry
from foldrl.agent.models import FCNLayers, FoldFCN

__all__ = ["PixelQ", "CanvasWindow", "Greedy", "argmax_bins", "observation_input"]


def observation_input(pixels: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """uint8 ``[..., H, W, 3]`` observation and goal -> float ``[B, 6, H, W]`` in [-0.5, 0.5]."""
    x = torch.cat([pixels, goal], dim=-1).reshape(-1, *pixels.shape[-3:-1], 6)
    return x.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)


@dataclass(frozen=True)
class CanvasWindow:
    """A window of one size on some canvases of a batch: for the k-th of ``items``, rows
    ``rows[k] .. rows[k] + height`` and columns ``cols[k] .. cols[k] + width`` (origins on the
    network's stride lattice)."""

    items: torch.Tensor  # [K] long: canvases of the batch
    rows: torch.Tensor  # [K] long
    cols: torch.Tensor
    height: int
    width: int

    @classmethod
    def cover(cls, valid: torch.Tensor, margin: tuple[int, int], stride: int = FCNLayers.stride,
              quantum: int = 32) -> list["CanvasWindow"]:
        """Windows over canvases ``valid [N, S, S]`` (S a multiple of ``stride``) that hold each canvas's
        True pixels with ``margin`` (before, after) pixels of context wherever the window is not cut by
        the canvas's edge. Sizes are rounded up to multiples of ``quantum`` so that canvases of similar
        extent share one window size (one network call each); canvases without a True pixel get none."""
        n, size = valid.shape[0], valid.shape[-1]
        if size % stride or valid.shape[-2] != size:
            raise ValueError(f"canvases must be square with sides a multiple of {stride}, got {tuple(valid.shape[1:])}")
        idx = torch.arange(size, device=valid.device)

        def span(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            first = torch.where(m, idx, size).min(dim=1).values
            last = torch.where(m, idx, -1).max(dim=1).values
            start = (first - margin[0]).clamp(min=0) // stride * stride
            end = ((last + 1 + margin[1] + stride - 1) // stride * stride).clamp(max=size)
            extent = ((end - start + quantum - 1) // quantum * quantum).clamp(max=size)
            return torch.minimum(start, size - extent), extent

        rows, heights = span(valid.any(dim=2))
        cols, widths = span(valid.any(dim=1))
        has = valid.reshape(n, -1).any(dim=1)
        key = heights * (size + 1) + widths
        windows = []
        for k in key[has].unique().tolist():
            items = ((key == k) & has).nonzero().reshape(-1)
            windows.append(cls(items, rows[items], cols[items], int(k // (size + 1)), int(k % (size + 1))))
        return windows

    def _origins(self) -> list[tuple[int, int]]:
        return list(zip(self.rows.tolist(), self.cols.tolist()))

    def gather(self, table: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
        """The window's pixels of ``table[which[k]]`` for a channels-last ``table [N, S, S, C]``:
        ``[K, height, width, C]`` (the sampling points of each canvas's window). One slice per
        window: far cheaper than one advanced-indexing gather over all of them."""
        h, w = self.height, self.width
        return torch.stack([table[k, r : r + h, c : c + w] for k, (r, c) in zip(which.tolist(), self._origins())])

    def paste(self, windows: torch.Tensor, out: torch.Tensor) -> None:
        """Write ``windows [K, C, height, width]`` into the batch's canvases ``out [N, C, S, S]``."""
        h, w = self.height, self.width
        windows = windows.to(out.dtype)
        for k, (item, (r, c)) in enumerate(zip(self.items.tolist(), self._origins())):
            out[item, :, r : r + h, c : c + w] = windows[k]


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

    def __init__(self, net: FoldFCN, grid: ActionGrid, resolution: int, scaled: bool = True, fast: bool = False,
                 crop: bool = True) -> None:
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
        self.crop = crop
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
        return PixelQ(self.net, grid, self.geometry.resolution, scaled=self.scaled, fast=self.fast, crop=self.crop)

    @property
    def device(self) -> torch.device:
        """Where the network's weights are (and so where it computes). Read from its first convolution's
        weight: inside a loss's functional call the weights are plain tensors, not parameters."""
        conv = next(m for m in self.net.modules() if isinstance(m, torch.nn.Conv2d))
        return conv.weight.device

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        """The network's heatmaps of canvases ``[B, 6, S, S]`` (fp32 out, whatever ran inside)."""
        if not self.fast:
            return self._heatmaps(x)
        with torch.autocast(x.device.type, dtype=torch.bfloat16):  # one copy: bf16 and channels_last at once
            return self._heatmaps(x.to(dtype=torch.bfloat16, memory_format=torch.channels_last)).float()

    def _heatmaps(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(TensorDict({"q_input": x}, batch_size=x.shape[:1]))["q_heatmaps"]

    def _inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The network input ``[B, 6, R, R]`` and fabric masks ``[B, R, R]`` of ``tensordict``, on this module's device."""
        pixels = tensordict["pixels"].to(self.device)
        x = observation_input(pixels, tensordict["goal_pixels"].to(self.device))
        return x, tensordict["fabric_mask"].to(self.device).reshape(-1, *pixels.shape[-3:-1])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = tensordict["pixels"]
        batch = pixels.shape[:-3]
        q_maps, valid = self.all_maps(*self._inputs(tensordict))
        for j, (q, ok) in enumerate(zip(q_maps, valid)):
            tensordict.set(("q_maps", f"scale_{j}"), q.reshape(*batch, *q.shape[1:]).to(pixels.device))
            tensordict.set(("pick_valid", f"scale_{j}"), ok.reshape(*batch, *ok.shape[1:]).to(pixels.device))
        return tensordict

    def read_maps(self, tensordict: TensorDictBase) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The per-scale Q-maps and valid masks that :meth:`forward` wrote, batch flattened: ``[B, n_rot, S_j, S_j]``."""
        n = len(self.grid.scales)
        q_maps = [tensordict["q_maps", f"scale_{j}"] for j in range(n)]
        valid = [tensordict["pick_valid", f"scale_{j}"] for j in range(n)]
        return [q.reshape(-1, *q.shape[-3:]) for q in q_maps], [v.reshape(-1, *v.shape[-3:]) for v in valid]

    def maps(self, x: torch.Tensor, rot: torch.Tensor, scale: int, need: torch.Tensor | None = None) -> torch.Tensor:
        """Q-maps ``[B, S, S]`` of bins (rot[b], scale) for inputs ``[B, 6, R, R]``. With ``crop`` and
        ``need`` (``[B, S, S]`` bool: the pixels that will be read) only the windows around the
        needed pixels are computed, NaN elsewhere."""
        if self.scaled:
            return self._canvas_heatmaps(x, rot, scale, need)[:, 0]
        return self._canvas_heatmaps(x, rot, 0, need)[:, scale]

    def _canvas_heatmaps(self, x: torch.Tensor, rot: torch.Tensor, canvas: int, need: torch.Tensor | None) -> torch.Tensor:
        """The network's heatmaps ``[B, C, S, S]`` of inputs ``x`` in bins (rot[b], canvas ``canvas``):
        whole, or with ``crop`` and ``need`` only the :class:`CanvasWindow` s that cover the needed
        pixels (NaN elsewhere; each canvas without a needed pixel is all NaN)."""
        if need is None or not self.crop:
            return self._run(self.geometry.warp(x, rot, canvas))
        windows = CanvasWindow.cover(need, self.net.receptive_field)
        size = need.shape[-1]
        if len(windows) == 1 and len(windows[0].items) == len(need) and windows[0].height == windows[0].width == size:
            return self._run(self.geometry.warp(x, rot, canvas))  # every canvas needs all of itself
        channels = 1 if self.scaled else len(self.grid.scales)
        heat = torch.full((len(need), channels, size, size), float("nan"), device=x.device)
        for window in windows:
            window.paste(self._run(self.geometry.warp(x[window.items], rot[window.items], canvas, window=window)), heat)
        return heat

    def pick_mask(self, mask: torch.Tensor, rot: torch.Tensor, scale: int) -> torch.Tensor:
        """Fabric masks ``[B, R, R]`` -> the pickable pixels ``[B, S, S]`` of bins (rot[b], scale)'s canvases."""
        m = mask.float().reshape(-1, 1, *mask.shape[-2:])
        return self.geometry.warp(m, rot, scale if self.scaled else 0, "nearest", "zeros")[:, 0] > 0.5

    def all_maps(self, x: torch.Tensor, mask: torch.Tensor, crop: bool | None = None) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Q-maps and valid-pick masks of every bin: per scale ``[B, n_rot, S_j, S_j]``; ``crop``
        (default: the module's) computes only each canvas's fabric window, NaN elsewhere."""
        crop = self.crop if crop is None else crop
        b = x.shape[0]
        n_rot = self.grid.rotations
        rot = torch.arange(n_rot, device=x.device).repeat(b)
        xs = x.repeat_interleave(n_rot, dim=0)
        ms = mask.float().reshape(b, 1, *mask.shape[-2:]).repeat_interleave(n_rot, dim=0)

        def canvas_maps(j: int) -> tuple[torch.Tensor, torch.Tensor]:
            """Heatmaps ``[B * n_rot, C, S, S]`` and valid picks ``[B * n_rot, S, S]`` of canvas scale j."""
            ok = self.geometry.warp(ms, rot, j, "nearest", "zeros")[:, 0] > 0.5
            return self._canvas_heatmaps(xs, rot, j, ok if crop else None), ok

        q_maps, valid = [], []
        if self.scaled:
            for j in range(len(self.grid.scales)):
                heat, ok = canvas_maps(j)
                size = ok.shape[-1]
                q_maps.append(heat[:, 0].reshape(b, n_rot, size, size))
                valid.append(ok.reshape(b, n_rot, size, size))
        else:
            heat, ok = canvas_maps(0)
            size = ok.shape[-1]
            for j in range(len(self.grid.scales)):
                q_maps.append(heat[:, j].reshape(b, n_rot, size, size))
                valid.append(ok.reshape(b, n_rot, size, size))
        return q_maps, valid

    def maps_by_scale(self, x: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor, pixel=None, fabric=None):
        """Each sample's own bin's Q-map, one scale at a time: yields ``(j, idx, maps [len(idx), S_j, S_j])``.
        Given ``pixel`` (``(row, col)`` per sample) and/or ``fabric`` (masks ``[B, R, R]``), only
        those pixels are read: with ``crop`` the rest of each map is not computed (NaN)."""
        for j in scale.unique().tolist():
            idx = (scale == j).nonzero().reshape(-1)
            need = None
            if pixel is not None or fabric is not None:
                size = self.geometry.canvas(j if self.scaled else 0)
                need = torch.zeros(len(idx), size, size, dtype=torch.bool, device=x.device)
                if fabric is not None:
                    need |= self.pick_mask(fabric[idx], rot[idx], j)
                if pixel is not None:
                    need[torch.arange(len(idx), device=x.device), pixel[0][idx], pixel[1][idx]] = True
            yield j, idx, self.maps(x[idx], rot[idx], j, need=need).float()

    def values_at(self, x: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """Q of each sample's own bin at its canvas pixel: ``[B]`` (the loss's single pixel), on ``x``'s device."""
        home, dev = x.device, self.device
        x, rot, scale, row, col = (t.to(dev) for t in (x, rot, scale, row, col))
        out = torch.empty(x.shape[0], dtype=torch.float32, device=dev)
        for _, idx, q in self.maps_by_scale(x, rot, scale, pixel=(row, col)):
            out[idx] = q[torch.arange(len(idx), device=dev), row[idx], col[idx]]
        return out.to(home)

    def greedy(self, tensordict: TensorDictBase, crop: bool | None = None) -> tuple[Greedy, list[torch.Tensor]]:
        """The best bin and pixel per sample of ``tensordict`` (read-only; on its device), and the per-scale
        maps ``[B, n_rot, S_j, S_j]`` (whole with ``crop=False``; on this module's device)."""
        home = tensordict["pixels"].device
        q_maps, valid = self.all_maps(*self._inputs(tensordict), crop=crop)
        best = argmax_bins(q_maps, valid)
        return Greedy(*(t.to(home) for t in (best.value, best.rot, best.scale, best.row, best.col))), q_maps

    @contextlib.contextmanager
    def evaluating(self):
        was = self.training
        self.eval()
        try:
            with torch.no_grad():
                yield self
        finally:
            self.train(was)
