"""The server's motion check: every waypoint of a commanded motion must lie in a configured box.

The box is in the robot base frame (metres). The fold server checks a driver's whole plan before
the arm moves and refuses the fold with the reason (``out_of_workspace``) otherwise; the fold
distance is capped too. A JSON file (``--safety=path``) sets the limits; without one they are
derived from the calibration: the workspace square plus a margin, from just under the table top
(the contact search presses at most ``press_depth`` into it) to ``max_height`` above it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["SafetyLimits", "SafetyError"]


DEFAULT_MAX_FOLD_DISTANCE = 0.45  # m


class SafetyError(ValueError):
    """Broken safety limits (the server refuses to start with them)."""


@dataclass(frozen=True)
class SafetyLimits:
    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]
    # the goal library's longest fold is the triangle's 0.40 m diagonal carry (30 cm towel); the box
    # bounds every waypoint besides
    max_fold_distance: float = DEFAULT_MAX_FOLD_DISTANCE

    def __post_init__(self) -> None:
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SafetyError(f"safety limit {name} must be a finite (min, max) with min < max, got {(lo, hi)!r}")
        if not (0 < self.max_fold_distance < 2):
            raise SafetyError(f"max_fold_distance must be in (0, 2) m, got {self.max_fold_distance!r}")

    @classmethod
    def around(cls, calibration, margin: float = 0.03, press_depth: float = 0.01, max_height: float = 0.35) -> "SafetyLimits":
        """The calibrated workspace square (any yaw) grown by ``margin``, z from ``table_z - press_depth``."""
        half = calibration.workspace_size / 2
        xs, ys = calibration.workspace_to_base(np.array([-half, half, half, -half]), np.array([-half, -half, half, half]))
        z0 = calibration.table_z
        return cls(
            x=(float(xs.min()) - margin, float(xs.max()) + margin),
            y=(float(ys.min()) - margin, float(ys.max()) + margin),
            z=(z0 - press_depth, z0 + max_height),
        )

    def check(self, waypoints: np.ndarray, distance: float | None = None) -> str | None:
        """``None`` when every waypoint (``[N, 3]``, base frame) is inside; else the reason."""
        if distance is not None and distance > self.max_fold_distance:
            return f"fold distance {distance:.3f} m exceeds the configured maximum {self.max_fold_distance:.3f} m"
        pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(pts).all():
            return "the motion plan has non-finite waypoints"
        for i, p in enumerate(pts):
            for axis, (lo, hi), v in zip("xyz", (self.x, self.y, self.z), p):
                if not (lo <= v <= hi):
                    return (
                        f"waypoint {i} ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m has {axis}={v:.3f} outside the safety box "
                        f"[{lo:.3f}, {hi:.3f}]"
                    )
        return None

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def save(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path) -> "SafetyLimits":
        try:
            d = json.loads(Path(path).read_text())
            return cls(x=tuple(d["x"]), y=tuple(d["y"]), z=tuple(d["z"]), max_fold_distance=float(d.get("max_fold_distance", DEFAULT_MAX_FOLD_DISTANCE)))
        except FileNotFoundError:
            raise SafetyError(f"safety file {path} does not exist") from None
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            if isinstance(err, SafetyError):
                raise
            raise SafetyError(f"safety file {path}: {type(err).__name__}: {err} (needs x, y, z as [min, max] metres)") from None
