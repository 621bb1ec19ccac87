"""The discrete action grid: rotation bins x scale bins, and their physical folds.

Rotation index ``i`` of ``n`` means the fold angle ``2*pi*i/n`` (conventions of
:mod:`envs.camera`). Scale index ``j`` means image scale ``beta_j`` and the fold distance
``unit_distance / beta_j``: one unit fold in the scaled image is a fold of ``unit/beta`` metres
(paper: unit 13 cm, scales 2, 1, 0.5 -> 6.5, 13, 26 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["ActionGrid", "GridGeometry", "TRAIN_GRID", "TEST_GRID"]


@dataclass(frozen=True)
class ActionGrid:
    rotations: int = 8
    scales: tuple[float, ...] = (2.0, 1.0, 0.5)
    unit_distance: float = 0.13

    def __post_init__(self) -> None:
        if not (isinstance(self.rotations, int) and self.rotations >= 1):
            raise ValueError(f"rotations must be an int >= 1, got {self.rotations!r}")
        scales = tuple(float(s) for s in self.scales)
        if not scales or any(not (math.isfinite(s) and s > 0) for s in scales):
            raise ValueError(f"scales must be a non-empty list of positive numbers, got {self.scales!r}")
        if len(set(scales)) != len(scales):
            raise ValueError(f"scales must be distinct, got {self.scales!r}")
        object.__setattr__(self, "scales", scales)
        if not (math.isfinite(self.unit_distance) and self.unit_distance > 0):
            raise ValueError(f"unit_distance must be a positive number of metres, got {self.unit_distance!r}")

    @property
    def angles(self) -> torch.Tensor:
        """Fold angle of each rotation bin, radians in ``[0, 2*pi)``."""
        return torch.arange(self.rotations, dtype=torch.float64) * (2 * math.pi / self.rotations)

    @property
    def distances(self) -> torch.Tensor:
        """Fold distance of each scale bin, metres."""
        return self.unit_distance / torch.tensor(self.scales, dtype=torch.float64)

    def as_dict(self) -> dict:
        return {"rotations": self.rotations, "scales": list(self.scales), "unit_distance": self.unit_distance}


TRAIN_GRID = ActionGrid()
TEST_GRID = ActionGrid(rotations=16, scales=(2.0, 1.5, 1.0, 2.0 / 3.0, 0.5))


# ---------------------------------------------------------------------------------------------
# Geometry: original image <-> the rotated/scaled image of bin (rotation i, scale j).
#
# The transformed image of bin (i, j) is the original rotated by -angle_i about its centre (so the
# fold direction angle_i points to the right, +col) and scaled by beta_j, on a square canvas of
# ceil(sqrt(2) * beta_j * R) pixels rounded up to a multiple of 8 (R: the original resolution; the diagonal, so no corner is lost). A unit fold to the right at transformed
# pixel (r', c') is the physical fold picked at from_transformed(r', c'), angle angle_i, distance
# unit / beta_j. Pixel coordinates name pixel centres (envs.camera); transformed pixels are
# integers on the canvas, original picks are fractional.
# ---------------------------------------------------------------------------------------------


def _rot(angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.cos(angle), torch.sin(angle)


class GridGeometry:
    """Pixel mappings and precomputed ``grid_sample`` grids of an :class:`ActionGrid` at one resolution."""

    def __init__(self, grid: ActionGrid, resolution: int, scaled: bool = True) -> None:
        if resolution < 8:
            raise ValueError(f"resolution must be >= 8, got {resolution!r}")
        self.grid = grid
        self.resolution = int(resolution)
        self.scaled = scaled  # False: the no-scale ablation (rotation only, canvas = R)
        self._grids: dict[tuple[str, int, str], torch.Tensor] = {}

    # ---- sizes
    def canvas(self, j: int) -> int:
        """Side of the canvas of scale ``j``: the scaled image's diagonal, so that every original pixel
        lands inside the canvas at every rotation (corners included; as Zeng et al. pad before rotating),
        rounded up to a multiple of 8, the network's stride, so that its heatmaps align with the canvas
        pixel for pixel (:class:`~foldrl.agent.models.FCNLayers`)."""
        return 8 * math.ceil(self.beta(j) * self.resolution * math.sqrt(2) / 8)

    def beta(self, j: int) -> float:
        return float(self.grid.scales[j]) if self.scaled else 1.0

    @property
    def canvas_sizes(self) -> list[int]:
        return [self.canvas(j) for j in range(len(self.grid.scales))]

    # ---- pixel mappings (vectorised over tensors)
    def _bin_params(self, rot, scale):
        """cos, sin, beta and the canvas centre of each (rot, scale), plus the original centre."""
        rot, scale = torch.as_tensor(rot), torch.as_tensor(scale)
        cos, sin = _rot(self.grid.angles[rot])
        beta = torch.tensor([self.beta(j) for j in range(len(self.grid.scales))], dtype=torch.float64)[scale]
        centre_t = (torch.tensor(self.canvas_sizes, dtype=torch.float64)[scale] - 1) / 2.0
        return cos, sin, beta, centre_t, (self.resolution - 1) / 2.0

    def to_transformed(self, row, col, rot, scale):
        """Original fractional pixel -> fractional pixel in the canvas of bin (rot, scale)."""
        row, col = torch.as_tensor(row, dtype=torch.float64), torch.as_tensor(col, dtype=torch.float64)
        cos, sin, beta, cj, c = self._bin_params(rot, scale)
        dx, dy = col - c, -(row - c)  # y up
        tx = beta * (cos * dx + sin * dy)  # rotate by -angle, scale by beta
        ty = beta * (-sin * dx + cos * dy)
        return cj - ty, cj + tx

    def from_transformed(self, row_t, col_t, rot, scale):
        """Fractional pixel in the canvas of bin (rot, scale) -> original fractional pixel."""
        row_t, col_t = torch.as_tensor(row_t, dtype=torch.float64), torch.as_tensor(col_t, dtype=torch.float64)
        cos, sin, beta, cj, c = self._bin_params(rot, scale)
        tx, ty = (col_t - cj) / beta, -(row_t - cj) / beta
        dx = cos * tx - sin * ty  # rotate back by +angle
        dy = sin * tx + cos * ty
        return c - dy, c + dx

    # ---- physical actions <-> bins
    def bins_of(self, action: torch.Tensor, tol_angle: float = 1e-3, tol_distance: float = 1e-4):
        """Logged physical actions ``[N, 4]`` -> (rot, scale, row_t, col_t, inside): the bins the action lies
        on, the nearest transformed pixel, and whether that pixel lies on the canvas (a pick near an image
        corner can fall outside a rotated canvas; the pixel is then clamped and ``inside`` is False).
        An action off the grid is an error naming it."""
        action = torch.as_tensor(action, dtype=torch.float64).reshape(-1, 4)
        step = 2 * math.pi / self.grid.rotations
        k = torch.round(action[:, 2] / step)
        off = (action[:, 2] - k * step).abs()
        rot = torch.remainder(k, self.grid.rotations).long()
        dist = self.grid.distances
        diff = (action[:, 3:4] - dist[None, :]).abs()
        dmin, scale = diff.min(dim=1)
        bad = (off > tol_angle) | (dmin > tol_distance)
        if bad.any():
            first = action[bad.nonzero()[0, 0]].tolist()
            raise ValueError(
                f"action (row, col, angle, distance) = {first} is not on the action grid "
                f"(angles k*{math.degrees(step):.2f} deg, distances {[round(float(d), 4) for d in dist]} m)"
            )
        row_t, col_t = self.to_transformed(action[:, 0], action[:, 1], rot, scale)
        sizes = torch.tensor(self.canvas_sizes)[scale]
        row_i, col_i = torch.round(row_t).long(), torch.round(col_t).long()
        inside = (row_i >= 0) & (col_i >= 0) & (row_i < sizes) & (col_i < sizes)
        row_i = torch.minimum(row_i.clamp(min=0), sizes - 1)
        col_i = torch.minimum(col_i.clamp(min=0), sizes - 1)
        return rot, scale, row_i, col_i, inside

    def action_of(self, rot, scale, row_t, col_t) -> torch.Tensor:
        """Bins and a transformed pixel -> physical actions ``[N, 4]`` (float32)."""
        rot, scale = torch.as_tensor(rot).reshape(-1), torch.as_tensor(scale).reshape(-1)
        row, col = self.from_transformed(torch.as_tensor(row_t).reshape(-1), torch.as_tensor(col_t).reshape(-1), rot, scale)
        angle = self.grid.angles[rot]
        distance = self.grid.distances[scale]
        return torch.stack([row, col, angle, distance], dim=-1).float()

    # ---- image warps
    def _theta(self, scale: int, inverse: bool) -> torch.Tensor:
        """affine_grid matrices [n_rot, 2, 3] mapping output to input normalised coordinates."""
        angle = self.grid.angles
        k = self.canvas(scale) / (self.beta(scale) * self.resolution)
        cos, sin = _rot(angle)
        if not inverse:  # original -> canvas j:  input coords = k R(-angle) output coords
            m = torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2) * k
        else:  # canvas j -> original: input coords = (1/k) R(angle) output coords
            m = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2) / k
        return torch.cat([m, torch.zeros(len(angle), 2, 1, dtype=m.dtype)], dim=-1).float()

    def sampling_grid(self, scale: int, inverse: bool = False, device: torch.device | str = "cpu") -> torch.Tensor:
        """Precomputed grid [n_rot, S, S, 2] (S: canvas of ``scale``, or R for ``inverse``), kept per device."""
        device = torch.device(device)
        key = ("inv" if inverse else "fwd", scale, str(device))
        if key not in self._grids:
            if device.type == "cpu":
                size = self.resolution if inverse else self.canvas(scale)
                theta = self._theta(scale, inverse)
                self._grids[key] = torch.nn.functional.affine_grid(
                    theta, [len(theta), 1, size, size], align_corners=False
                )
            else:  # the CPU grid, copied once: the same sampling points on every device
                self._grids[key] = self.sampling_grid(scale, inverse).to(device)
        return self._grids[key]

    def warp(self, images: torch.Tensor, rot: torch.Tensor, scale: int, mode: str = "bilinear", padding: str = "border",
             window=None) -> torch.Tensor:
        """Images ``[B, C, R, R]`` -> their bin-(rot[b], scale) canvases ``[B, C, S, S]``. Canvas pixels
        beyond the original image repeat its border (``padding="border"``, the table for observations)
        or are zero (``padding="zeros"``, for masks). With ``window`` (a
        :class:`~foldrl.agent.qfunction.CanvasWindow`) only each canvas's window is sampled:
        ``[B, C, window.height, window.width]``."""
        grids = self.sampling_grid(scale, device=images.device)
        rot = torch.as_tensor(rot, device=images.device)
        # a window's sampling points are gathered from the table directly, never the whole canvas's
        grid = grids[rot] if window is None else window.gather(grids, rot)
        grid = grid.to(images.device, images.dtype)
        return torch.nn.functional.grid_sample(images, grid, mode=mode, padding_mode=padding, align_corners=False)

    def unwarp(self, maps: torch.Tensor, rot: torch.Tensor, scale: int, fill: float = float("nan")) -> torch.Tensor:
        """Canvas maps ``[B, C, S, S]`` of bins (rot[b], scale) -> the original frame ``[B, C, R, R]``;
        original pixels that the canvas does not cover get ``fill``."""
        grid = self.sampling_grid(scale, True, maps.device)[torch.as_tensor(rot, device=maps.device)].to(maps.dtype)
        out = torch.nn.functional.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        cover = torch.nn.functional.grid_sample(
            torch.ones_like(maps[:, :1]), grid, mode="nearest", padding_mode="zeros", align_corners=False
        )
        return torch.where(cover > 0.5, out, torch.full_like(out, fill))
