"""Fold environments: one TorchRL ``EnvBase`` interface (:mod:`envs.base`), several backends.

``make_env(backend, **kwargs)`` builds a backend by name; ``BACKENDS`` lists them.
This package never imports ``foldrl``.
"""

from __future__ import annotations

from envs.base import ACTION_FIELDS, FoldEnv, FoldStatus, ResetMode, fold_action, reset_request
from envs.camera import CameraModel
from envs.success import SuccessMeasure

__all__ = [
    "ACTION_FIELDS",
    "BACKENDS",
    "CameraModel",
    "FoldEnv",
    "FoldStatus",
    "ResetMode",
    "SuccessMeasure",
    "fold_action",
    "make_env",
    "reset_request",
]


def _ideal():
    from envs.ideal import IdealFoldEnv

    return IdealFoldEnv


def _sapien():
    from envs.sapien_cloth import SapienClothFoldEnv

    return SapienClothFoldEnv


def _hardware():
    from envs.hardware.client import HardwareFoldEnv

    return HardwareFoldEnv


BACKENDS = {"ideal": _ideal, "sapien": _sapien, "hardware": _hardware}


def make_env(backend: str = "ideal", **kwargs) -> FoldEnv:
    """Build the fold env ``backend`` (one of ``BACKENDS``) with its keyword arguments."""
    try:
        factory = BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown env backend {backend!r}; available: {sorted(BACKENDS)}") from None
    return factory()(**kwargs)
