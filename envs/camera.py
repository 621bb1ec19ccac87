"""Camera model: pixels of the top-down image <-> workspace metres.

Conventions (shared by every backend, every policy and the goal library):

* The workspace is a square of ``workspace_size`` metres centred on the origin, seen from above.
  Workspace axes: ``x`` to the right of the image, ``y`` towards the top of the image (right-handed,
  ``z`` up, out of the table).
* Pixel ``(row, col)`` names the *centre* of that pixel; rows grow downwards, columns to the right.
  Fractional pixels are allowed and mean points between pixel centres.
* A fold angle ``theta`` (radians) is measured in the image from the +col axis (pointing right)
  counter-clockwise as seen in the image, i.e. towards the top of the image. Because ``y`` points
  up, the same angle is the ordinary counter-clockwise angle in workspace coordinates, and the place
  point of a fold is ``pick + distance * (cos theta, sin theta)`` in metres, or in pixels
  ``d_col = +cos(theta) * distance / pixel_size``, ``d_row = -sin(theta) * distance / pixel_size``.

Defaults are the paper's: 200 x 200 px over a 0.33 m square.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CameraModel", "fold_place_point"]


@dataclass(frozen=True)
class CameraModel:
    """Orthographic top-down camera over a square workspace."""

    resolution: int = 200
    workspace_size: float = 0.33

    def __post_init__(self) -> None:
        if not isinstance(self.resolution, int) or self.resolution < 8:
            raise ValueError(f"camera resolution must be an int >= 8 pixels, got {self.resolution!r}")
        if not (math.isfinite(self.workspace_size) and self.workspace_size > 0):
            raise ValueError(f"workspace_size must be a positive number of metres, got {self.workspace_size!r}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.resolution, self.resolution)

    @property
    def pixel_size(self) -> float:
        """Metres per pixel."""
        return self.workspace_size / self.resolution

    def pixel_to_world(self, row, col):
        """Pixel coordinates (scalars or arrays) -> workspace ``(x, y)`` in metres."""
        row = np.asarray(row, dtype=np.float64)
        col = np.asarray(col, dtype=np.float64)
        half = self.workspace_size / 2
        x = (col + 0.5) * self.pixel_size - half
        y = half - (row + 0.5) * self.pixel_size
        return x, y

    def world_to_pixel(self, x, y):
        """Workspace ``(x, y)`` in metres (scalars or arrays) -> fractional ``(row, col)``."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        half = self.workspace_size / 2
        col = (x + half) / self.pixel_size - 0.5
        row = (half - y) / self.pixel_size - 0.5
        return row, col

    def contains_pixel(self, row: float, col: float) -> bool:
        """Whether a fractional pixel lies inside the image (pixel centres span [0, resolution-1])."""
        lim = self.resolution - 0.5
        return -0.5 <= row <= lim and -0.5 <= col <= lim


def fold_place_point(pick_xy, angle: float, distance: float) -> tuple[float, float]:
    """Where a fold of ``distance`` metres at ``angle`` (see module conventions) puts the pick point."""
    return (pick_xy[0] + distance * math.cos(angle), pick_xy[1] + distance * math.sin(angle))
