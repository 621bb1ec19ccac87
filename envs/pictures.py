"""Pictures of fold states: labelled image sheets and fold arrows (OpenCV only, RGB uint8 in/out)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from envs.camera import CameraModel

__all__ = ["draw_fold_arrow", "image_sheet", "save_png", "upscale"]


def upscale(image: np.ndarray, min_size: int = 200) -> np.ndarray:
    """Nearest-neighbour upscaling so small images stay readable in sheets."""
    factor = max(1, int(math.ceil(min_size / image.shape[0])))
    return cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST) if factor > 1 else image


def draw_fold_arrow(
    image: np.ndarray, camera: CameraModel, row: float, col: float, angle: float, distance: float,
    colour=(230, 30, 30),
) -> np.ndarray:
    """A copy of ``image`` (at any display scale of ``camera``'s grid) with the fold drawn as an arrow."""
    out = np.ascontiguousarray(image.copy())
    scale = out.shape[0] / camera.resolution
    length = distance / camera.pixel_size
    start = ((col + 0.5) * scale, (row + 0.5) * scale)
    end = (start[0] + math.cos(angle) * length * scale, start[1] - math.sin(angle) * length * scale)
    thickness = max(1, int(round(out.shape[0] / 120)))
    to_int = lambda p: (int(round(p[0])), int(round(p[1])))  # noqa: E731
    cv2.arrowedLine(out, to_int(start), to_int(end), colour, thickness, cv2.LINE_AA, tipLength=0.2)
    cv2.circle(out, to_int(start), thickness + 1, colour, -1, cv2.LINE_AA)
    return out


def image_sheet(images: Sequence[np.ndarray], titles: Sequence[str] | None = None, columns: int = 4) -> np.ndarray:
    """Tile equally sized RGB images into one sheet with a title strip above each."""
    if not images:
        raise ValueError("image_sheet needs at least one image")
    images = [upscale(np.asarray(im)) for im in images]
    h, w = images[0].shape[:2]
    strip = 22 if titles else 0
    columns = min(columns, len(images))
    rows = int(math.ceil(len(images) / columns))
    sheet = np.full((rows * (h + strip + 4), columns * (w + 4), 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        y, x = r * (h + strip + 4) + strip, c * (w + 4)
        sheet[y : y + h, x : x + w] = cv2.resize(im, (w, h), interpolation=cv2.INTER_NEAREST)
        if titles:
            cv2.putText(sheet, str(titles[i])[:40], (x + 2, y - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet


def save_png(path: str | Path, image: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {path}")
    return path
