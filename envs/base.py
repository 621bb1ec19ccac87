"""The fold-env interface every backend implements (analytic model, SAPIEN+cloth, hardware client).

One ``step`` is one whole fold (grasp, lift, move, release, settle).

Observation keys (all backends, all resolutions):

========================  ======================  ============================================
key                        spec                    meaning
========================  ======================  ============================================
``pixels``                 uint8 ``[H, W, 3]``     top-down RGB image at the observation pose
``fabric_mask``            bool ``[H, W]``         colour mask of the towel in ``pixels``
``goal_pixels``            uint8 ``[H, W, 3]``     this episode's goal image, zeros for no goal
``fold_status``            int64 ``[1]``           :class:`FoldStatus` of the last fold
``fold_count``             int64 ``[1]``           folds since the last reset
``success``                bool ``[1]``            the goal is satisfied (``SuccessMeasure``)
``iou``                    float32 ``[1]``         fabric-mask IoU against the goal (0 w/o goal)
``goal_mismatch``          float32 ``[1]``         registered mismatch fraction (1 w/o goal)
========================  ======================  ============================================

``reward`` is 1 and ``terminated`` True when the state satisfies the goal; ``truncated`` is True
once ``max_folds`` folds were made since the reset.

Action: a float32 vector ``[4]`` = ``(row, col, angle, distance)``: the pick pixel (fractional
pixels allowed), the fold angle in radians in ``[0, 2*pi)`` and the fold distance in metres, with
the conventions of :mod:`envs.camera`. Policies map their own bins to these values; the env never
sees bins. :func:`fold_action` builds one.

Reset: the input tensordict may carry ``reset_mode`` (a :class:`ResetMode`, default
``default_reset`` of the env) and ``goal_pixels`` (the goal for the new episode; absent or all zero
means no goal). ``get_state()``/``set_state()`` save and restore the simulator state exactly; after
``set_state`` a ``reset`` with ``ResetMode.KEEP`` returns its observation.
"""

from __future__ import annotations

import abc
import enum
import math
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.appearance import FabricColour
from envs.camera import CameraModel
from envs.success import GoalTemplate, SuccessMeasure

__all__ = ["FoldEnv", "FoldStatus", "ResetMode", "fold_action", "reset_request", "MAX_FOLD_DISTANCE", "ACTION_FIELDS"]

ACTION_FIELDS = ("row", "col", "angle", "distance")
MAX_FOLD_DISTANCE = 0.5  # metres; longer than any fold inside a 0.33 m workspace


class FoldStatus(enum.IntEnum):
    """Outcome of one fold, reported in ``fold_status``; anything but OK/NO_OP flags the transition."""

    OK = 0
    NO_OP = 1  # a valid fold that moved nothing (e.g. the pick missed the fabric)
    UNREACHABLE = 2  # the arm cannot reach the pose (IK failure, joint limits)
    GRASP_FAILED = 3
    OUT_OF_WORKSPACE = 4  # refused: the motion would leave the configured workspace
    SIM_UNSTABLE = 5  # the simulator diverged (NaN, exploded, escaped); the env recovered by a reset
    ABORTED = 6
    ROBOT_ERROR = 7


class ResetMode(enum.IntEnum):
    KEEP = 0  # keep the current fabric state (continuing); only the fold counter and goal reset
    FLAT = 1  # flat and centred, exactly (goal images)
    FLAT_JITTERED = 2  # flat, centred up to the env's small random rotation/offset (evaluation trials)
    SOFT = 3  # grasp the centre, lift, drop (data collection)

    @classmethod
    def parse(cls, value) -> "ResetMode":
        if isinstance(value, cls):
            return value
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(f"unknown reset mode {value!r}; choose from {[m.name.lower() for m in cls]}") from None
        if isinstance(value, torch.Tensor):
            value = int(value.reshape(-1)[0])
        try:
            return cls(int(value))
        except ValueError:
            raise ValueError(f"unknown reset mode {value!r}; choose from {[m.name.lower() for m in cls]}") from None


def fold_action(row: float, col: float, angle: float, distance: float) -> torch.Tensor:
    """Action tensor for one fold; the angle is wrapped into ``[0, 2*pi)``."""
    return torch.tensor([row, col, float(angle) % (2 * math.pi), distance], dtype=torch.float32)


def reset_request(mode: ResetMode | str | int, goal_pixels=None) -> TensorDict:
    """The tensordict to pass to ``env.reset``: a reset mode and, optionally, the episode's goal image."""
    td = TensorDict({"reset_mode": torch.tensor(int(ResetMode.parse(mode)))}, batch_size=[])
    if goal_pixels is not None:
        td.set("goal_pixels", torch.as_tensor(goal_pixels))
    return td


class FoldEnv(EnvBase, abc.ABC):
    """Base class of the fold backends. Subclasses implement the five ``_fabric_*``/``_render`` hooks."""

    backend_name: ClassVar[str] = "abstract"
    saves_state: ClassVar[bool] = True  # get_state/set_state work (not on a real robot)

    def __init__(
        self,
        *,
        resolution: int = 200,
        workspace_size: float = 0.33,
        towel_size: float = 0.30,
        max_folds: int = 10,
        default_reset: str | ResetMode = ResetMode.FLAT_JITTERED,
        flat_jitter_deg: float = 2.0,
        flat_jitter_m: float = 0.004,
        success: SuccessMeasure | None = None,
        fabric_colour: FabricColour | None = None,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.camera = CameraModel(resolution=resolution, workspace_size=workspace_size)
        if not (0 < towel_size < workspace_size):
            raise ValueError(
                f"towel_size must be positive and smaller than workspace_size={workspace_size} m, got {towel_size!r}"
            )
        if not (isinstance(max_folds, int) and max_folds >= 1):
            raise ValueError(f"max_folds must be an int >= 1, got {max_folds!r}")
        if flat_jitter_deg < 0 or flat_jitter_m < 0:
            raise ValueError(f"flat jitter must be >= 0, got {flat_jitter_deg!r} deg and {flat_jitter_m!r} m")
        self.towel_size = float(towel_size)
        self.max_folds = max_folds
        self.default_reset = ResetMode.parse(default_reset)
        self.flat_jitter_deg = float(flat_jitter_deg)
        self.flat_jitter_m = float(flat_jitter_m)
        self.success_measure = success or SuccessMeasure()
        self.fabric_colour = fabric_colour or FabricColour()
        self._rng = np.random.default_rng(seed)
        self._fold_count = 0
        self._goal: GoalTemplate | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        h, w = self.camera.shape
        image = Bounded(low=0, high=255, shape=(h, w, 3), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(
            pixels=image,
            fabric_mask=Binary(shape=(h, w), dtype=torch.bool, device=self.device),
            goal_pixels=image.clone(),
            fold_status=Categorical(n=len(FoldStatus), shape=(1,), dtype=torch.int64, device=self.device),
            fold_count=Bounded(low=0, high=self.max_folds, shape=(1,), dtype=torch.int64, device=self.device),
            success=Binary(shape=(1,), dtype=torch.bool, device=self.device),
            iou=Bounded(low=0.0, high=1.0, shape=(1,), dtype=torch.float32, device=self.device),
            goal_mismatch=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            shape=(),
            device=self.device,
        )
        self.action_spec = Bounded(
            low=torch.tensor([-0.5, -0.5, 0.0, 0.0]),
            high=torch.tensor([h - 0.5, w - 0.5, 2 * math.pi, MAX_FOLD_DISTANCE]),
            shape=(4,),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        flag = Binary(shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(), device=self.device
        )

    # ------------------------------------------------------------------ backend hooks
    @abc.abstractmethod
    def _fabric_reset(self, mode: ResetMode) -> None:
        """Bring the fabric into the state of ``mode`` (never called with KEEP); randomness from ``self._rng``."""

    @abc.abstractmethod
    def _fabric_fold(self, pick_xy: tuple[float, float], angle: float, distance: float) -> FoldStatus:
        """Execute one fold; ``pick_xy`` in workspace metres. Report failures, never raise for them."""

    @abc.abstractmethod
    def _render(self) -> np.ndarray:
        """The current top-down RGB image, uint8 ``[H, W, 3]``."""

    def _fabric_mask(self, pixels: np.ndarray) -> np.ndarray:
        """The fabric mask of ``pixels``: the colour rule (the hardware client takes the server's)."""
        return self.fabric_colour.mask(pixels)

    @abc.abstractmethod
    def _fabric_state(self) -> dict[str, Any]:
        """A picklable snapshot of the simulator state (copies, not views)."""

    @abc.abstractmethod
    def _fabric_set_state(self, state: dict[str, Any]) -> None:
        """Restore a snapshot made by ``_fabric_state``."""

    # ------------------------------------------------------------------ state
    def physical_settings(self) -> dict[str, Any]:
        """The backend's own physical parameters beyond the common ones (for a simulator: its material,
        solver and motion settings), JSON-able; collection records them with every session of a
        dataset. ``{}`` where a backend has none to report."""
        return {}

    def get_state(self) -> dict[str, Any]:
        return {"backend": self.backend_name, "resolution": self.camera.resolution, "fabric": self._fabric_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        if state.get("backend") != self.backend_name:
            raise ValueError(f"state was saved by backend {state.get('backend')!r}, this env is {self.backend_name!r}")
        self._fabric_set_state(state["fabric"])

    # ------------------------------------------------------------------ goals
    def set_goal(self, goal_pixels) -> None:
        """Set the goal of the current episode (``None`` or an all-zero image: no goal)."""
        if goal_pixels is None:
            self._goal = None
            return
        goal = np.asarray(goal_pixels.cpu() if isinstance(goal_pixels, torch.Tensor) else goal_pixels)
        if goal.shape != (*self.camera.shape, 3):
            raise ValueError(f"goal_pixels must have shape {(*self.camera.shape, 3)}, got {goal.shape}")
        if not goal.any():
            self._goal = None
            return
        goal = goal.astype(np.uint8)
        self._goal = self.success_measure.prepare(goal, self.fabric_colour.mask(goal), self.camera)

    @property
    def goal(self) -> GoalTemplate | None:
        return self._goal

    # ------------------------------------------------------------------ TorchRL
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _observation(self, status: FoldStatus) -> tuple[TensorDict, bool]:
        pixels = np.ascontiguousarray(self._render())
        mask = self._fabric_mask(pixels)
        if self._goal is not None:
            score = self.success_measure.score(pixels, mask, self._goal, self.camera)
            success, iou, mismatch = score.success, score.iou, score.mismatch
            goal = self._goal.pixels
        else:
            success, iou, mismatch = False, 0.0, 1.0
            goal = np.zeros_like(pixels)
        td = TensorDict(
            {
                "pixels": torch.from_numpy(pixels),
                "fabric_mask": torch.from_numpy(mask),
                "goal_pixels": torch.from_numpy(np.ascontiguousarray(goal)),
                "fold_status": torch.tensor([int(status)], dtype=torch.int64),
                "fold_count": torch.tensor([self._fold_count], dtype=torch.int64),
                "success": torch.tensor([success]),
                "iou": torch.tensor([iou], dtype=torch.float32),
                "goal_mismatch": torch.tensor([mismatch], dtype=torch.float32),
            },
            batch_size=[],
            device=self.device,
        )
        return td, success

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mode = self.default_reset
        goal = None
        if tensordict is not None:
            if "reset_mode" in tensordict.keys():
                mode = ResetMode.parse(tensordict["reset_mode"])
            if "goal_pixels" in tensordict.keys():
                goal = tensordict["goal_pixels"]
        if mode is not ResetMode.KEEP:
            self._fabric_reset(mode)
        self.set_goal(goal)
        self._fold_count = 0
        td, _ = self._observation(FoldStatus.OK)
        td.set("done", torch.tensor([False]))
        td.set("terminated", torch.tensor([False]))
        td.set("truncated", torch.tensor([False]))
        return td

    def _parse_action(self, action: torch.Tensor) -> tuple[float, float, float, float]:
        values = action.detach().reshape(-1).to(torch.float64).cpu().tolist()
        if len(values) != 4:
            raise ValueError(f"a fold action has 4 values {ACTION_FIELDS}, got {len(values)}: {values}")
        row, col, angle, distance = values
        bad = [f"{n}={v!r}" for n, v in zip(ACTION_FIELDS, values) if not math.isfinite(v)]
        if bad:
            raise ValueError(f"fold action has non-finite values: {', '.join(bad)}")
        if not self.camera.contains_pixel(row, col):
            raise ValueError(
                f"pick pixel (row={row:.2f}, col={col:.2f}) lies outside the {self.camera.resolution}x"
                f"{self.camera.resolution} image"
            )
        if not (0.0 <= distance <= MAX_FOLD_DISTANCE):
            raise ValueError(f"fold distance must be in [0, {MAX_FOLD_DISTANCE}] m, got {distance!r}")
        return row, col, angle % (2 * math.pi), distance

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        row, col, angle, distance = self._parse_action(tensordict["action"])
        x, y = self.camera.pixel_to_world(row, col)
        status = self._fabric_fold((float(x), float(y)), angle, distance)
        self._fold_count += 1
        td, success = self._observation(FoldStatus(status))
        truncated = self._fold_count >= self.max_folds
        td.set("reward", torch.tensor([1.0 if success else 0.0], dtype=torch.float32))
        td.set("terminated", torch.tensor([success]))
        td.set("truncated", torch.tensor([truncated]))
        td.set("done", torch.tensor([success or truncated]))
        return td
