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

__all__ = ["ActionGrid", "TRAIN_GRID", "TEST_GRID"]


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
