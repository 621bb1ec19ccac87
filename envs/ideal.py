"""``IdealFoldEnv``: an idealised, analytic model of folding a thin sheet. Fast, exact, not physical.

This backend is for unit tests, CI and quick experiments. It is **not** a substitute for the
physical SAPIEN+cloth simulator: there is no cloth dynamics, no friction, no drape and no grasp.

The model:

* The towel is a dense grid of material points (spacing at most half a pixel, so the rendered
  towel has no holes), each with a 2-D position on the table and an integer stacking level.
* A fold (pick point ``p`` moved by ``distance`` at ``angle`` to ``q``) reflects every point on the
  pick side of the fold line -- the perpendicular bisector of ``p -> q`` -- across that line. The
  moved part lands on top of everything, its own layer order reversed (it is turned over), so layer
  order is kept exactly. All layers under the pick side move together (the gripper grasps through
  the stack). Lengths are preserved: the sheet never stretches.
* If the whole sheet lies on the pick side (a pick near the far edge, pulled away from the towel),
  the crease would lie beyond the sheet: the gripper drags the towel by ``distance`` instead.
* A pick that misses the fabric (no material within half a pixel of it), or a zero-length fold, is a
  valid no-op (``FoldStatus.NO_OP``).
* Soft reset is an idealised stand-in for "grasp the centre, lift, drop": the towel lands at a
  random rotation, partly folded onto itself (1-3 random folds toward its middle), centred in the
  workspace up to a 1 cm random offset.
* Rendering is a top-down orthographic view: upper layers occlude lower ones; each extra layer
  under a pixel darkens it (stacked layers visible), the edge of an upper layer draws a darker line
  (creases and flap edges visible), and a darker hem runs along the towel's edges (orientation and
  turned-over flaps visible). Towel blue on a light table: see :mod:`envs.appearance`.

Each fold plus render costs ~1 ms at 64 px and ~15 ms at 200 px on one CPU core.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from envs.appearance import HEM_RGB, TABLE_RGB, TOWEL_RGB
from envs.base import FoldEnv, FoldStatus, ResetMode

__all__ = ["IdealFoldEnv"]

HEM_WIDTH = 0.010  # metres
LAYER_DARKENING = 0.18  # brightness lost per extra layer under a pixel
MIN_SHADE = 0.46
EDGE_SHADE = 0.8  # brightness factor on the edge of an upper layer


class IdealFoldEnv(FoldEnv):
    """Analytic fold env (see module docstring). Extra argument: ``points_per_pixel`` (>= 2)."""

    backend_name = "ideal"

    def __init__(self, *, points_per_pixel: float = 2.0, **kwargs) -> None:
        super().__init__(**kwargs)
        if points_per_pixel < 1.5:
            raise ValueError(f"points_per_pixel must be >= 1.5 to render without holes, got {points_per_pixel!r}")
        n = int(math.ceil(self.towel_size / (self.camera.pixel_size / points_per_pixel))) + 1
        u = np.linspace(0.0, 1.0, n)
        uu, vv = np.meshgrid(u, u, indexing="xy")
        self._material = np.stack([uu.ravel() - 0.5, vv.ravel() - 0.5], axis=1) * self.towel_size
        edge = np.minimum.reduce([uu, 1 - uu, vv, 1 - vv]).ravel() * self.towel_size
        self._hem = edge < HEM_WIDTH
        self._xy = self._material.copy()
        self._z = np.zeros(len(self._material), np.int64)
        self._raster_cache: dict[str, np.ndarray] | None = None

    @property
    def num_points(self) -> int:
        return len(self._material)

    # ------------------------------------------------------------------ geometry
    def _place_flat(self, angle: float, offset: tuple[float, float]) -> None:
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        self._xy = self._material @ rot.T + np.asarray(offset)
        self._z = np.zeros(len(self._material), np.int64)
        self._raster_cache = None

    def _reflect(self, pick_xy, angle: float, distance: float) -> bool:
        """Fold the pick side of the bisector over; returns whether anything moved."""
        u = np.array([math.cos(angle), math.sin(angle)])
        mid = np.asarray(pick_xy) + 0.5 * distance * u
        side = (self._xy - mid) @ u
        moving = side < 0
        if distance <= 0 or not moving.any():
            return False
        if moving.all():  # the crease would lie beyond the sheet: the gripper drags the towel
            self._xy += distance * u
            self._raster_cache = None
            return True
        self._xy[moving] -= 2.0 * side[moving, None] * u
        z_moving = self._z[moving]
        self._z[moving] = self._z.max() + 1 + (z_moving.max() - z_moving)
        _, self._z = np.unique(self._z, return_inverse=True)  # keep levels compact
        self._z = self._z.astype(np.int64)
        self._raster_cache = None
        return True

    # ------------------------------------------------------------------ hooks
    def _fabric_reset(self, mode: ResetMode) -> None:
        rng = self._rng
        if mode is ResetMode.FLAT:
            self._place_flat(0.0, (0.0, 0.0))
        elif mode is ResetMode.FLAT_JITTERED:
            angle = math.radians(rng.uniform(-self.flat_jitter_deg, self.flat_jitter_deg))
            offset = rng.uniform(-self.flat_jitter_m, self.flat_jitter_m, size=2)
            self._place_flat(angle, tuple(offset))
        elif mode is ResetMode.SOFT:
            # Dropped from the centre: lands at a random yaw, partly folded onto itself, near the middle.
            self._place_flat(rng.uniform(0, 2 * math.pi), (0.0, 0.0))
            for _ in range(int(rng.integers(1, 4))):
                pick = self._xy[rng.integers(len(self._xy))]
                to_centre = self._xy.mean(axis=0) - pick
                angle = math.atan2(to_centre[1], to_centre[0]) + rng.normal(0.0, 0.5)
                self._reflect(pick, angle, rng.uniform(0.04, 0.16))
            centre = 0.5 * (self._xy.min(axis=0) + self._xy.max(axis=0))
            self._xy += np.clip(rng.normal(0.0, 0.01, size=2), -0.02, 0.02) - centre
            self._raster_cache = None
        else:  # pragma: no cover - KEEP never reaches the hook
            raise ValueError(f"unexpected reset mode {mode!r}")

    def _fabric_fold(self, pick_xy, angle: float, distance: float) -> FoldStatus:
        if not self._on_sheet(pick_xy):
            return FoldStatus.NO_OP
        return FoldStatus.OK if self._reflect(pick_xy, angle, distance) else FoldStatus.NO_OP

    def _on_sheet(self, pick_xy) -> bool:
        """Whether the pick grasps the sheet: its pixel shows fabric, or (a pick on the sheet's own edge,
        e.g. the tip of a folded corner, whose pixel may round off the sheet) material lies within half
        a pixel of it."""
        row, col = self.camera.world_to_pixel(*pick_xy)
        r, c = int(round(float(row))), int(round(float(col)))
        res = self.camera.resolution
        if 0 <= r < res and 0 <= c < res and self._raster()["layers"][r, c] > 0:
            return True
        gap = np.min(np.sum((self._xy - np.asarray(pick_xy, np.float64)) ** 2, axis=1))
        return bool(gap <= (0.5 * self.camera.pixel_size) ** 2)

    def _fabric_state(self) -> dict[str, Any]:
        return {"xy": self._xy.copy(), "z": self._z.copy()}

    def _fabric_set_state(self, state: dict[str, Any]) -> None:
        xy, z = np.asarray(state["xy"], np.float64), np.asarray(state["z"], np.int64)
        if xy.shape != self._xy.shape or z.shape != self._z.shape:
            raise ValueError(
                f"state has {xy.shape[0]} points, this env has {self._xy.shape[0]}: it was made with another "
                "towel size, resolution or points_per_pixel"
            )
        self._xy, self._z = xy.copy(), z.copy()
        self._raster_cache = None

    # ------------------------------------------------------------------ rendering
    def _raster(self) -> dict[str, np.ndarray]:
        """Per-pixel layer count, top level and whether the top point is hem (cached per state)."""
        if self._raster_cache is not None:
            return self._raster_cache
        res = self.camera.resolution
        row, col = self.camera.world_to_pixel(self._xy[:, 0], self._xy[:, 1])
        r = np.rint(row).astype(np.int64)
        c = np.rint(col).astype(np.int64)
        inside = (r >= 0) & (r < res) & (c >= 0) & (c < res)
        idx = np.flatnonzero(inside)
        pix = r[idx] * res + c[idx]
        levels = int(self._z.max()) + 1
        keys, first = np.unique(pix * levels + self._z[idx], return_index=True)
        key_pix = keys // levels
        layers = np.bincount(key_pix, minlength=res * res)
        last = np.r_[key_pix[1:] != key_pix[:-1], True] if len(key_pix) else np.zeros(0, bool)
        top = np.full(res * res, -1, np.int64)
        top[key_pix[last]] = keys[last] % levels
        hem = np.zeros(res * res, bool)
        hem[key_pix[last]] = self._hem[idx[first[last]]]
        self._raster_cache = {
            "layers": layers.reshape(res, res),
            "top": top.reshape(res, res),
            "hem": hem.reshape(res, res),
        }
        return self._raster_cache

    def layer_count(self) -> np.ndarray:
        """Ground-truth number of fabric layers under each pixel (for tests and diagnostics)."""
        return self._raster()["layers"].copy()

    def _render(self) -> np.ndarray:
        raster = self._raster()
        layers, top, hem = raster["layers"], raster["top"], raster["hem"]
        fabric = layers > 0
        colour = np.where(hem[..., None], np.array(HEM_RGB, np.float32), np.array(TOWEL_RGB, np.float32))
        shade = np.maximum(MIN_SHADE, 1.0 - LAYER_DARKENING * (layers - 1)).astype(np.float32)
        padded = np.pad(top, 1, constant_values=-1)
        edge = np.zeros_like(fabric)
        for dr, dc in ((0, 1), (2, 1), (1, 0), (1, 2)):
            neighbour = padded[dr : dr + top.shape[0], dc : dc + top.shape[1]]
            edge |= (neighbour < top) & (neighbour >= 0)  # the visible edge of an upper layer
        shade = np.where(edge, shade * EDGE_SHADE, shade)
        image = np.where(fabric[..., None], colour * shade[..., None], np.array(TABLE_RGB, np.float32))
        return np.clip(image + 0.5, 0, 255).astype(np.uint8)
