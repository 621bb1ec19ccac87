"""How the towel and the table look, and the colour mask that finds the towel in an RGB image.

Every backend renders (or, on the robot, buys) a towel of a saturated blue on a low-saturation table,
so one colour rule finds the fabric in any of their images: hue in the blue band, saturation well
above the table's, and not too dark. Shading of stacked layers changes brightness only, so folded
regions stay inside the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TOWEL_RGB", "HEM_RGB", "TABLE_RGB", "FabricColour", "fabric_mask"]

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
