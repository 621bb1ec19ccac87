"""Image-based goal success: does the current image show the goal's fabric configuration?

The measure compares two RGB images of the same camera, so it works on rendered and on real
images alike:

0. Both images are resampled to a working grid of ``working_pixel_m`` (2 mm), so the measure
   means the same at every camera resolution.
1. **Registration.** The paper notes that raw IoU is sensitive to small offsets of the towel and
   needs registration. The current fabric mask is aligned to the goal's by the rigid motion that
   maximises mask IoU, searched over rotations within ``max_rotation_deg`` (grid of
   ``rotation_step_deg``) with the translation for each rotation from phase correlation (plain and
   Hann-windowed: the window keeps a towel cut by the view's border from pulling the estimate),
   capped at ``max_shift_m``; no motion at all is always a candidate.
2. **Mismatch map** on the aligned images: a pixel disagrees if it is fabric in one image and not
   in the other, or fabric in both but with brightness (HSV value, averaged over the fabric within
   ``shade_blur_m``) differing by more than ``shade_tolerance``: stacked layers, hems and crease
   edges change brightness, so this is the layer-structure check. Goal fabric where the motion
   brings in the part of the scene that the camera did not see counts as disagreeing, as in the IoU
   that chose the motion: a state satisfies a goal by showing it, and a towel that lies further out
   of view than the goal does not show the goal's fabric there. (Leaving that part out of the
   comparison had passed, at 0.000, 4 of 30 double-triangle trials replayed on the physical backend
   whose particles lay 1.5-2.5 cm RMS from the goal's after the best rigid motion; the trials passed
   now lie 0.3-0.8 cm from it: ``docs/log.md``.)
3. Disagreeing regions thinner than ``ignore_thinner_than_m`` are dropped (a morphological
   opening): they are the sub-centimetre slivers that any two executions of the same folds differ
   by, and the thin strip along the view's border that a small motion brings in. What remains, as a
   fraction of the goal's fabric area, is the **mismatch**; the state satisfies the goal iff
   ``mismatch <= threshold``, where a goal's threshold (:meth:`SuccessMeasure.threshold`) is
   ``max_mismatch``, but at most ``max_mismatch_area_m2`` of disagreeing area. A fraction alone
   scales the tolerance with the goal's size: on a goal as large as the flat towel 3% is 26 cm^2,
   more than the whole of the small inward fold on the physical backend (a corner flap of 6 cm legs;
   60 jittered flat starts lay 13-27 cm^2 from that goal, median 17, and 59 counted as reaching
   it). The executions of one program differ by a few blobs at folded edges, whatever the goal's
   size: the trials that pass lie within 7.3 cm^2 (0.03 of the four-layer goals' ~240 cm^2), and
   the larger goals' programs repeat at 0.000 on that backend. 10 cm^2 lies between (a ratio of
   1.37 to 7.3 and 1.34 to 13.4; ``docs/log.md``).

``iou`` is reported besides, unregistered, as the paper's progress measure (its Fig. 4).

The default thresholds are calibrated by ``recipes/calibrate_success.py`` (method in
:mod:`foldrl.evaluation.success_calibration`, numbers per backend and resolution in
``docs/success_calibration_<backend>_<px>px.md``): each goal's own fold program, executed from the
standard flat start, must count as success in >= 95% of trials, while the start, the other goals'
programs and the random policy rarely do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from envs.appearance import fabric_mask
from envs.camera import CameraModel

__all__ = ["SuccessMeasure", "GoalTemplate", "GoalScore", "mask_iou"]


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    if union == 0:
        return 0.0
    return float(np.logical_and(a, b).sum() / union)


def _value(pixels: np.ndarray) -> np.ndarray:
    return pixels.max(axis=-1).astype(np.float32) / 255.0  # HSV value channel


def _smoothed_value(value: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Brightness averaged over the fabric only (normalised convolution), so edges do not bleed in."""
    if sigma_px <= 0:
        return value
    m = mask.astype(np.float32)
    num = cv2.GaussianBlur(value * m, (0, 0), sigma_px)
    den = cv2.GaussianBlur(m, (0, 0), sigma_px)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0).astype(np.float32)


@dataclass(frozen=True)
class GoalTemplate:
    """A goal image prepared once for repeated scoring (mask and brightness at the working grid)."""

    pixels: np.ndarray
    mask: np.ndarray  # at the camera's resolution
    work_mask: np.ndarray  # at the working grid
    work_value: np.ndarray
    area_m2: float  # the goal's fabric area as the camera sees it

    @property
    def empty(self) -> bool:
        return not bool(self.mask.any())


@dataclass(frozen=True)
class GoalScore:
    success: bool
    iou: float
    mismatch: float
    rotation_deg: float = 0.0
    shift_px: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SuccessMeasure:
    max_mismatch: float = 0.03
    max_mismatch_area_m2: float = 0.001  # 10 cm^2: binds on goals over 333 cm^2 (of the flat towel's 900)
    shade_tolerance: float = 0.12
    shade_blur_m: float = 0.008
    ignore_thinner_than_m: float = 0.012
    max_rotation_deg: float = 6.0
    rotation_step_deg: float = 1.0
    max_shift_m: float = 0.03
    working_pixel_m: float = 0.002

    def __post_init__(self) -> None:
        if not (math.isfinite(self.working_pixel_m) and self.working_pixel_m > 0):
            raise ValueError(f"SuccessMeasure.working_pixel_m must be a positive number, got {self.working_pixel_m!r}")
        for name in ("max_mismatch", "max_mismatch_area_m2", "shade_tolerance", "shade_blur_m", "ignore_thinner_than_m",
                     "max_shift_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"SuccessMeasure.{name} must be a finite number >= 0, got {value!r}")
        if not (self.rotation_step_deg > 0 and self.max_rotation_deg >= 0):
            raise ValueError(
                f"SuccessMeasure needs rotation_step_deg > 0 and max_rotation_deg >= 0, got "
                f"{self.rotation_step_deg!r} and {self.max_rotation_deg!r}"
            )

    # -- goal preparation -------------------------------------------------------------------------
    def _working_size(self, camera: CameraModel) -> int:
        return max(16, int(round(camera.workspace_size / self.working_pixel_m)))

    def _to_working(self, pixels: np.ndarray, mask: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
        """Mask (float, 0..1) and brightness resampled to the working grid of ``working_pixel_m``."""
        n = self._working_size(camera)
        interp = cv2.INTER_LINEAR if n >= mask.shape[0] else cv2.INTER_AREA
        work_mask = cv2.resize(mask.astype(np.float32), (n, n), interpolation=interp)
        work_value = cv2.resize(_value(pixels), (n, n), interpolation=interp)
        return work_mask, work_value

    def prepare(self, goal_pixels: np.ndarray, goal_mask: np.ndarray | None, camera: CameraModel) -> GoalTemplate:
        goal_pixels = np.ascontiguousarray(goal_pixels, dtype=np.uint8)
        if goal_mask is None:
            goal_mask = fabric_mask(goal_pixels)
        goal_mask = np.asarray(goal_mask, bool)
        work_mask, work_value = self._to_working(goal_pixels, goal_mask, camera)
        work_mask = work_mask > 0.5
        area = float(work_mask.sum()) * self.working_pixel_m**2
        return GoalTemplate(pixels=goal_pixels, mask=goal_mask, work_mask=work_mask, work_value=work_value, area_m2=area)

    def threshold(self, goal: GoalTemplate) -> float:
        """The largest mismatch (a fraction of the goal's fabric area) that satisfies ``goal``:
        ``max_mismatch``, or less on a goal larger than ``max_mismatch_area_m2 / max_mismatch``."""
        if goal.area_m2 <= 0:
            return self.max_mismatch
        return min(self.max_mismatch, self.max_mismatch_area_m2 / goal.area_m2)

    # -- scoring ----------------------------------------------------------------------------------
    def _kernel(self) -> np.ndarray:
        size = max(3, int(math.ceil(self.ignore_thinner_than_m / self.working_pixel_m)))
        size += 1 - size % 2  # the smallest odd size covering the width
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))

    def _register(self, cur: np.ndarray, goal: GoalTemplate):
        """Rigid motion (2x3 matrix, rotation in degrees, shift in working px) aligning ``cur`` to the goal."""
        h, w = cur.shape
        centre = ((w - 1) / 2.0, (h - 1) / 2.0)
        ref = goal.work_mask.astype(np.float32)
        max_shift = self.max_shift_m / self.working_pixel_m
        identity = np.array([[1, 0, 0], [0, 1, 0]], np.float64)
        hann = cv2.createHanningWindow((w, h), cv2.CV_32F)
        best = (mask_iou(cur > 0.5, goal.work_mask), identity, 0.0, (0.0, 0.0))
        n = int(math.floor(self.max_rotation_deg / self.rotation_step_deg + 1e-9))
        for k in range(-n, n + 1):
            angle = k * self.rotation_step_deg
            rot = cv2.getRotationMatrix2D(centre, angle, 1.0)
            rotated = cv2.warpAffine(cur, rot, (w, h), flags=cv2.INTER_LINEAR) if k else cur
            # the plain estimate, and one with a Hann window: a towel cut by the view's border confuses the
            # plain one (measured: 2.1 cm off for a 2.5 cm shift of the double triangle), the windowed one not
            for window in (None, hann):
                (dx, dy), _ = cv2.phaseCorrelate(ref, rotated, window)
                norm = math.hypot(dx, dy)
                if not math.isfinite(norm):
                    dx = dy = 0.0
                elif norm > max_shift:
                    dx, dy = dx * max_shift / norm, dy * max_shift / norm
                matrix = rot.copy()
                matrix[0, 2] -= dx
                matrix[1, 2] -= dy
                moved = cv2.warpAffine(cur, matrix, (w, h), flags=cv2.INTER_LINEAR) > 0.5
                iou = mask_iou(moved, goal.work_mask)
                if iou > best[0]:
                    best = (iou, matrix, angle, (-dx, -dy))
        return best[1], best[2], best[3]

    def score(self, pixels: np.ndarray, mask: np.ndarray, goal: GoalTemplate, camera: CameraModel) -> GoalScore:
        """Score an observation against a prepared goal."""
        mask = np.asarray(mask, bool)
        if mask.shape != goal.mask.shape:
            raise ValueError(f"observation mask {mask.shape} and goal mask {goal.mask.shape} differ in size")
        iou = mask_iou(mask, goal.mask)
        if goal.empty:
            return GoalScore(success=False, iou=0.0, mismatch=1.0)
        cur_mask, cur_value = self._to_working(pixels, mask, camera)
        matrix, angle, shift = self._register(cur_mask, goal)
        h, w = cur_mask.shape
        aligned = cv2.warpAffine(cur_mask, matrix, (w, h), flags=cv2.INTER_LINEAR) > 0.5
        # where the moved image has no pixel (brought in from outside the camera's view) it shows no fabric:
        # goal fabric there is not shown, so it disagrees (strips thinner than the opening's width drop out)
        value = cv2.warpAffine(cur_value, matrix, (w, h), flags=cv2.INTER_LINEAR)
        sigma = self.shade_blur_m / self.working_pixel_m
        value = _smoothed_value(value, aligned, sigma)
        goal_value = _smoothed_value(goal.work_value, goal.work_mask, sigma)
        both = aligned & goal.work_mask
        differ = (aligned ^ goal.work_mask) | (both & (np.abs(value - goal_value) > self.shade_tolerance))
        differ = cv2.morphologyEx(differ.astype(np.uint8), cv2.MORPH_OPEN, self._kernel()).astype(bool)
        mismatch = float(differ.sum() / goal.work_mask.sum())
        return GoalScore(
            success=mismatch <= self.threshold(goal), iou=iou, mismatch=mismatch, rotation_deg=angle, shift_px=shift
        )
