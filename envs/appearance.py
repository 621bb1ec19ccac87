"""How the towel and the table look, the colour mask that finds the towel in an RGB image, and where
a flat towel lies in that mask (``locate_flat_towel``, which places the goal programs on the towel).

Every backend renders (or, on the robot, buys) a towel of a saturated blue on a low-saturation table,
so one colour rule finds the fabric in any of their images: hue in the blue band, saturation well
above the table's, and not too dark. Shading of stacked layers changes brightness only, so folded
regions stay inside the mask.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TOWEL_RGB", "HEM_RGB", "TABLE_RGB", "FabricColour", "FlatTowelPose", "fabric_mask", "locate_flat_towel"]

TOWEL_RGB = (52, 104, 214)  # the towel body
HEM_RGB = (30, 62, 150)  # a darker hem stripe along the edges (shows orientation and layer edges)
TABLE_RGB = (206, 199, 186)  # light, low-saturation table


@dataclass(frozen=True)
class FabricColour:
    """Colour rule for the fabric mask, in OpenCV HSV units (H in [0, 180), S and V in [0, 255])."""

    hue_low: int = 95
    hue_high: int = 130
    min_saturation: int = 90
    min_value: int = 40

    def mask(self, pixels: np.ndarray) -> np.ndarray:
        """Boolean ``[H, W]`` mask of fabric pixels in a ``uint8 [H, W, 3]`` RGB image."""
        pixels = np.asarray(pixels)
        if pixels.ndim != 3 or pixels.shape[-1] != 3 or pixels.dtype != np.uint8:
            raise ValueError(
                f"fabric_mask expects a uint8 [H, W, 3] RGB image, got dtype {pixels.dtype} shape {pixels.shape}"
            )
        hsv = cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2HSV)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        return (h >= self.hue_low) & (h <= self.hue_high) & (s >= self.min_saturation) & (v >= self.min_value)


_DEFAULT = FabricColour()


def fabric_mask(pixels: np.ndarray) -> np.ndarray:
    """The default colour rule applied to an RGB image."""
    return _DEFAULT.mask(pixels)


def snap_to_fabric(mask: np.ndarray, row: float, col: float) -> tuple[float, float, bool] | None:
    """A pick pixel moved to the nearest fabric pixel of ``mask`` (as the real system does):
    ``(row, col, moved)``, the pixel itself when it lies on the fabric; None when no fabric is in view."""
    if not mask.any():
        return None
    r = int(np.clip(round(float(row)), 0, mask.shape[0] - 1))
    c = int(np.clip(round(float(col)), 0, mask.shape[1] - 1))
    if mask[r, c]:
        return float(row), float(col), False
    rows, cols = np.nonzero(mask)
    k = int(np.argmin((rows - row) ** 2 + (cols - col) ** 2))
    return float(rows[k]), float(cols[k]), True


@dataclass(frozen=True)
class FlatTowelPose:
    """Where a flat square towel lies: its centre ``(x, y)`` in workspace metres and its turn (radians,
    counter-clockwise, within +-45 deg) from the workspace axes; ``misfit`` is the fraction of the
    square's pixels that the mask and the fitted square disagree on."""

    x: float
    y: float
    angle: float
    misfit: float


def locate_flat_towel(mask: np.ndarray, camera, side: float, max_misfit: float = 0.05) -> FlatTowelPose | None:
    """The pose of a flat square towel of about ``side`` metres from its fabric mask, finer than a pixel.

    A first guess from the minimum-area rectangle of the largest fabric region. Then the towel's outline
    is sampled where the mask changes between neighbouring pixels (the midpoints of such pairs), each
    sample is given to the nearest side of the guess (the corners left out), and two pairs of parallel
    lines are fitted to them by least squares: their common direction is the turn, their midlines the
    centre. The outline's hundreds of samples average the pixel steps out, so the estimate is good to
    well under a pixel: on the 64 px SAPIEN render within 0.22 deg and 0.35 mm of the simulated
    particles in 12 jittered starts (asserted in ``tests/test_sapien_env.py``; the analytic env's in
    ``tests/test_goals_and_success.py``). ``None`` when the mask is not a flat square of about that size:
    sides more than 7 % off, or more than ``max_misfit`` of the square's pixels disagreeing with the mask
    (a crumpled or folded towel, or one partly out of view)."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 2 or not mask.any():
        return None
    regions, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    (c_col, c_row), _, rect_deg = cv2.minAreaRect(max(regions, key=cv2.contourArea))
    centre = np.array([float(v) for v in camera.pixel_to_world(c_row, c_col)])
    angle = math.radians(((-rect_deg) + 45.0) % 90.0 - 45.0)  # image rows grow downwards: the turn's sign flips
    px = camera.pixel_size
    # outline samples: midpoints of 4-neighbour pixel pairs on either side of the mask's border
    rows, cols = np.indices(mask.shape)
    wx, wy = camera.pixel_to_world(rows, cols)
    horiz = mask[:, 1:] != mask[:, :-1]
    vert = mask[1:, :] != mask[:-1, :]
    points = np.concatenate([
        np.stack([(wx[:, 1:] + wx[:, :-1])[horiz] / 2, wy[:, 1:][horiz]], axis=1),
        np.stack([wx[1:, :][vert], (wy[1:, :] + wy[:-1, :])[vert] / 2], axis=1),
    ])
    half = np.array([side / 2, side / 2])
    for _ in range(3):  # refit with each better guess: the samples' sides and the corners to drop follow it
        n = np.array([math.cos(angle), math.sin(angle)])
        m = np.array([-n[1], n[0]])
        u, v = (points - centre) @ n, (points - centre) @ m
        on_u = np.abs(u) >= np.abs(v)
        near = np.abs(np.where(on_u, u - np.sign(u) * half[0], v - np.sign(v) * half[1])) <= 2.0 * px
        clear = np.where(on_u, np.abs(v) <= half[1] - 2.0 * px, np.abs(u) <= half[0] - 2.0 * px)
        groups = [
            points[near & clear & on_u & (u > 0)], points[near & clear & on_u & (u < 0)],
            points[near & clear & ~on_u & (v > 0)], points[near & clear & ~on_u & (v < 0)],
        ]
        if min(len(g) for g in groups) < 3:
            return None
        scatter = [np.cov((g - g.mean(axis=0)).T, bias=True) * len(g) for g in groups]
        turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # a v-side's normal is the u-normal turned by 90 deg
        total = scatter[0] + scatter[1] + turn.T @ (scatter[2] + scatter[3]) @ turn
        n = np.linalg.eigh(total)[1][:, 0]
        angle = (math.atan2(n[1], n[0]) + math.pi / 4) % (math.pi / 2) - math.pi / 4
        n = np.array([math.cos(angle), math.sin(angle)])
        m = np.array([-n[1], n[0]])
        d = [g.mean(axis=0) @ axis for g, axis in zip(groups, (n, n, m, m))]
        half = np.array([(d[0] - d[1]) / 2, (d[2] - d[3]) / 2])
        centre = n * (d[0] + d[1]) / 2 + m * (d[2] + d[3]) / 2
    if np.any(np.abs(2 * half / side - 1.0) > 0.07):
        return None
    u = (wx - centre[0]) * n[0] + (wy - centre[1]) * n[1]
    v = (wx - centre[0]) * m[0] + (wy - centre[1]) * m[1]
    inside = (np.abs(u) <= half[0]) & (np.abs(v) <= half[1])
    misfit = float((inside != mask).sum() / max(1, inside.sum()))
    if misfit > max_misfit:
        return None
    return FlatTowelPose(float(centre[0]), float(centre[1]), float(angle), misfit)
