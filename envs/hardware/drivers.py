"""Robot drivers of the fold server: what moves an arm for ``fold``, ``soft_reset``, ``flat_reset``
and ``home``.

A driver plans a fold first (:meth:`Driver.plan_fold`: every TCP waypoint in the base frame, which
the server checks against its safety box) and executes it only if the plan passes. Its methods run
on the server's one motion thread; :meth:`Driver.stop` is called from the serving thread when an
``abort`` arrives and must make the running motion end soon with status ``aborted``.

* :class:`SimDriver` -- the simulated robot: a fold env of this package (by default the SAPIEN
  Panda + Newton towel) behind the server. Its base frame is the simulated workspace frame (table
  centre, table top at z = 0), its camera :class:`~envs.hardware.cameras.SimCamera`.
* :class:`FrankyDriver` -- a Franka Panda / FR3 through ``franky-control``: above the pick point,
  descend until the contact force exceeds a threshold, grasp with franky's ``Gripper``, lift,
  straight-line move, lower, release, retract, back to the observation pose.

Statuses are the wire names of :data:`envs.hardware.protocol.FOLD_STATUSES`.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from envs.base import FoldStatus, ResetMode, fold_action, reset_request

__all__ = ["Driver", "FoldPlan", "SimDriver", "FrankyDriver", "Outcome", "console_operator"]

Outcome = tuple[str, str]  # (fold status name, reason; "" when ok)


@dataclass
class FoldPlan:
    pick: np.ndarray  # base frame [3], on the table surface
    direction: np.ndarray  # base frame unit [2]
    distance: float  # metres
    yaw: float  # hand yaw about base z, radians
    waypoints: np.ndarray  # [N, 3] every TCP target of the motion, base frame (the safety check's input)
    info: dict = field(default_factory=dict)

    @property
    def place(self) -> np.ndarray:
        return np.array([*(self.pick[:2] + self.distance * self.direction), self.pick[2]])


def _lift_height(distance: float) -> float:
    return min(0.20, max(0.03, 0.4 * distance))


def _hand_yaw(direction: np.ndarray) -> float:
    """Fingers across the fold direction, the half turn nearest yaw 0 (the observation pose's)."""
    yaw = (math.atan2(direction[1], direction[0]) + math.pi / 2) % math.pi
    return yaw - math.pi if yaw > math.pi / 2 else yaw


class Driver(abc.ABC):
    name = "abstract"

    def __init__(self) -> None:
        self._stop = threading.Event()

    # plan and motions (motion thread)
    @abc.abstractmethod
    def plan_fold(self, pick: np.ndarray, direction: np.ndarray, distance: float) -> FoldPlan:
        """The whole motion of a fold, planned before anything moves."""

    @abc.abstractmethod
    def fold(self, plan: FoldPlan) -> Outcome: ...

    @abc.abstractmethod
    def soft_reset(self, centre: np.ndarray | None) -> Outcome:
        """Grasp the towel at ``centre`` (base frame, from the last picture; None: no towel seen), lift, drop."""

    @abc.abstractmethod
    def flat_reset(self, jittered: bool) -> Outcome: ...

    @abc.abstractmethod
    def home(self) -> Outcome:
        """Back to the observation pose (where the camera was calibrated)."""

    def soft_reset_waypoints(self, centre: np.ndarray) -> np.ndarray:
        """TCP targets of a soft reset at ``centre`` (checked by the server like a fold's)."""
        return np.zeros((0, 3))

    # from the serving thread
    def stop(self) -> None:
        self._stop.set()

    def begin_motion(self) -> None:
        self._stop.clear()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def health(self) -> dict:
        return {}

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------- simulated robot
class SimDriver(Driver):
    """A fold env of this package as the robot (``backend`` of :func:`envs.make_env`).

    Its base frame is the env's workspace frame, so the calibration that goes with it is
    :meth:`Calibration.exact` of the env's camera (``SimCamera.calibration``)."""

    name = "sim"

    def __init__(self, backend: str = "sapien", seed: int = 0, **env_kwargs) -> None:
        super().__init__()
        from envs import make_env

        self.backend = backend
        self.env = make_env(backend, seed=seed, max_folds=1_000_000, default_reset=ResetMode.FLAT, **env_kwargs)
        if hasattr(self.env, "stop_request"):
            self.env.stop_request = self._stop.is_set
        self.env.reset(reset_request(ResetMode.FLAT))

    def plan_fold(self, pick, direction, distance) -> FoldPlan:
        lift = _lift_height(distance)
        place = pick[:2] + distance * direction
        mid = (pick[:2] + place) / 2
        above = 0.08
        waypoints = np.array([
            [*pick[:2], pick[2] + above], pick, [*mid, pick[2] + lift], [*place, pick[2] + 0.012], [*place, pick[2] + above],
        ])
        return FoldPlan(np.asarray(pick, float), np.asarray(direction, float), float(distance), _hand_yaw(direction), waypoints)

    def fold(self, plan: FoldPlan) -> Outcome:
        row, col = self.env.camera.world_to_pixel(plan.pick[0], plan.pick[1])
        angle = math.atan2(plan.direction[1], plan.direction[0])
        from tensordict import TensorDict

        td = self.env.step(TensorDict({"action": fold_action(float(row), float(col), angle, plan.distance)}, batch_size=[]))
        status = FoldStatus(int(td["next", "fold_status"]))
        reason = {
            FoldStatus.UNREACHABLE: "inverse kinematics found no top-down grasp for a pose of the plan",
            FoldStatus.OUT_OF_WORKSPACE: "the place point lies off the table",
            FoldStatus.SIM_UNSTABLE: "the cloth simulation diverged; the towel was reset flat",
            FoldStatus.ABORTED: "aborted",
            FoldStatus.NO_OP: "nothing to fold",
            FoldStatus.GRASP_FAILED: "no cloth under the fingers",
        }.get(status, "")
        return status.name.lower(), reason

    def _reset(self, mode: ResetMode) -> Outcome:
        self.env.reset(reset_request(mode))
        return ("aborted", "aborted") if self.stop_requested else ("ok", "")

    def soft_reset(self, centre) -> Outcome:
        return self._reset(ResetMode.SOFT)

    def flat_reset(self, jittered: bool) -> Outcome:
        return self._reset(ResetMode.FLAT_JITTERED if jittered else ResetMode.FLAT)

    def home(self) -> Outcome:
        return "ok", ""

    def image(self) -> np.ndarray:
        return self.env.reset(reset_request(ResetMode.KEEP))["pixels"].numpy()

    def health(self) -> dict:
        return {"backend": self.backend, "events": dict(getattr(self.env, "events", {}))}

    def close(self) -> None:
        self.env.close()


# ---------------------------------------------------------------------- Franka through franky
def console_operator(message: str) -> bool:
    """Ask the person at the robot (the server's terminal) to do something; True once confirmed."""
    try:
        answer = input(f"\n[operator] {message}\n  press Enter when done, or type 'no' to refuse: ")
    except EOFError:
        return False
    return answer.strip().lower() not in ("no", "n")


def _top_down_quaternion(yaw: float) -> list[float]:
    """(x, y, z, w) of the hand pointing down (180 deg about x), turned by ``yaw`` about base z."""
    return [math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0]


class FrankyDriver(Driver):
    """A Franka arm through ``franky-control`` (``pip install franky-control``; franky-sim for tests).

    ``table_z`` is the table top in the base frame (from the calibration). ``observation_joints``
    is the pose the camera was calibrated at. ``realtime_ignore`` runs without a real-time kernel
    (franky-sim, or a quick check; never for real folding). ``operator`` is asked to lay the towel
    flat for a flat reset (None: flat resets are refused)."""

    name = "franky"
    READY = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)

    def __init__(
        self,
        host: str,
        *,
        table_z: float,
        observation_joints=READY,
        dynamics: float = 0.15,
        approach_height: float = 0.08,
        press_depth: float = 0.01,
        contact_force: float = 5.0,
        release_height: float = 0.012,
        soft_reset_height: float = 0.22,
        grasp_force: float = 20.0,
        gripper_speed: float = 0.05,
        realtime_ignore: bool = False,
        operator: Callable[[str], bool] | None = None,
    ) -> None:
        super().__init__()
        import franky

        if not (0.0 < dynamics <= 1.0):
            raise ValueError(f"dynamics must be in (0, 1], got {dynamics!r}")
        if not (0.0 < contact_force <= 30.0):
            raise ValueError(f"contact_force must be in (0, 30] N, got {contact_force!r}")
        self.franky = franky
        rt = franky.RealtimeConfig.Ignore if realtime_ignore else franky.RealtimeConfig.Enforce
        self.robot = franky.Robot(host, realtime_config=rt)
        self.robot.relative_dynamics_factor = dynamics
        self.gripper = franky.Gripper(host)
        self.table_z = float(table_z)
        self.observation_joints = [float(v) for v in observation_joints]
        if len(self.observation_joints) != 7:
            raise ValueError(f"observation_joints needs 7 values, got {observation_joints!r}")
        self.approach_height, self.press_depth = float(approach_height), float(press_depth)
        self.contact_force, self.release_height = float(contact_force), float(release_height)
        self.soft_reset_height = float(soft_reset_height)
        self.grasp_force, self.gripper_speed = float(grasp_force), float(gripper_speed)
        self.operator = operator
        self.last_contact_z: float | None = None  # TCP height where the last descent stopped

    # -------------------------------------------------------------- motions
    def _pose(self, point, yaw: float):
        return self.franky.Affine([float(v) for v in point], _top_down_quaternion(yaw))

    def _run(self, motion) -> None:
        """Execute a motion asynchronously, polling for ``stop``; raises _Abort when stopped."""
        self.robot.move(motion, asynchronous=True)
        while not self.robot.join_motion(0.02):
            if self.stop_requested:
                self.robot.stop()
                self._wait_until_still()
                raise _Abort
        if self.stop_requested:
            raise _Abort

    def _wait_until_still(self) -> None:
        """Let a stopped or failed motion end (the next one may be of another type only then)."""
        try:
            self.robot.join_motion(5.0)
        except Exception:  # a stopped motion reports its preemption ("Move command preempted"): it has ended
            pass

    def _to(self, point, yaw: float) -> None:
        self._run(self.franky.CartesianMotion(self._pose(point, yaw), self.franky.ReferenceType.Absolute))

    def _descend_to_contact(self, point, yaw: float) -> float:
        """Move down towards ``point`` until the vertical contact force exceeds the threshold.

        franky-sim reports zero external force, so there the descent always ends at ``point`` (the
        table top minus ``press_depth``)."""
        m = self.franky.Measure
        motion = self.franky.CartesianMotion(self._pose(point, yaw), self.franky.ReferenceType.Absolute)
        touch = (m.FORCE_Z > self.contact_force) | (m.FORCE_Z < -self.contact_force)
        motion.add_reaction(self.franky.Reaction(touch, self.franky.CartesianStopMotion()))
        self._run(motion)
        z = float(self.robot.current_cartesian_state.pose.end_effector_pose.translation[2])
        self.last_contact_z = z
        return z

    def _observation_pose(self) -> None:
        self._run(self.franky.JointMotion(self.observation_joints))

    def _guarded(self, body: Callable[[], Outcome]) -> Outcome:
        errors = tuple(getattr(self.franky, n) for n in (
            "Exception", "InvalidMotionTypeException", "MotionReuseException", "ReactionRecursionException", "GripperException",
        ))
        try:
            self._wait_until_still()
            if self.robot.has_errors:
                self.robot.recover_from_errors()
            return body()
        except _Abort:
            return "aborted", "stopped by an abort request"
        except errors as err:  # libfranka's control, command, network errors; franky's motion and gripper errors
            self._wait_until_still()
            try:
                self.robot.recover_from_errors()
            except errors:
                pass
            return "robot_error", f"{type(err).__name__}: {err}"

    def plan_fold(self, pick, direction, distance) -> FoldPlan:
        pick = np.asarray(pick, float)
        direction = np.asarray(direction, float)
        z0 = self.table_z
        lift = _lift_height(distance)
        place = pick[:2] + distance * direction
        waypoints = np.array([
            [*pick[:2], z0 + self.approach_height],  # above the pick point
            [*pick[:2], z0 - self.press_depth],  # the contact search's deepest target
            [*pick[:2], z0 + lift],  # lifted
            [*place, z0 + lift],  # the straight-line move
            [*place, z0 + self.release_height],  # lowered
            [*place, z0 + self.approach_height],  # retracted
        ])
        return FoldPlan(pick, direction, float(distance), _hand_yaw(direction), waypoints)

    def fold(self, plan: FoldPlan) -> Outcome:
        def body() -> Outcome:
            w, yaw = plan.waypoints, plan.yaw
            self.gripper.move(0.08, self.gripper_speed)
            self._to(w[0], yaw)
            z = self._descend_to_contact(w[1], yaw)
            if not self.gripper.grasp(0.0, self.gripper_speed, self.grasp_force, epsilon_inner=0.005, epsilon_outer=0.02):
                self._to(w[0], yaw)
                self._observation_pose()
                return "grasp_failed", f"the gripper closed on nothing at z={z:.3f} m"
            for target in w[2:5]:  # lift, the straight-line move, lower: exactly the checked waypoints
                self._to(target, yaw)
            self.gripper.open(self.gripper_speed)
            self._to(w[5], yaw)
            self._observation_pose()
            return "ok", ""

        return self._guarded(body)

    def soft_reset_waypoints(self, centre) -> np.ndarray:
        z0 = self.table_z
        return np.array([[*centre[:2], z0 + self.approach_height], [*centre[:2], z0 - self.press_depth],
                         [*centre[:2], z0 + self.soft_reset_height]])

    def soft_reset(self, centre) -> Outcome:
        if centre is None:
            return "no_op", "no towel in view to grasp"

        def body() -> Outcome:
            w = self.soft_reset_waypoints(centre)
            self.gripper.move(0.08, self.gripper_speed)
            self._to(w[0], 0.0)
            self._descend_to_contact(w[1], 0.0)
            if not self.gripper.grasp(0.0, self.gripper_speed, self.grasp_force, epsilon_inner=0.005, epsilon_outer=0.02):
                self._observation_pose()
                return "grasp_failed", "the gripper closed on nothing at the towel centre"
            self._to(w[2], 0.0)
            self.gripper.open(self.gripper_speed)  # the drop
            time.sleep(1.0)  # let the towel land before the next picture
            self._observation_pose()
            return "ok", ""

        return self._guarded(body)

    def flat_reset(self, jittered: bool) -> Outcome:
        if self.operator is None:
            return "aborted", "a flat reset needs the operator: start the server with --operator=console"
        outcome = self._guarded(lambda: (self._observation_pose(), ("ok", ""))[1])
        if outcome[0] != "ok":
            return outcome
        if not self.operator("lay the towel flat and centred under the camera"):
            return "aborted", "the operator refused the flat reset"
        return "ok", ""

    def home(self) -> Outcome:
        return self._guarded(lambda: (self._observation_pose(), ("ok", ""))[1])

    def health(self) -> dict:
        state = self.robot.state
        return {"robot_mode": str(state.robot_mode), "has_errors": bool(self.robot.has_errors),
                "last_contact_z": self.last_contact_z}

    def close(self) -> None:
        try:
            self.robot.stop()
        except Exception:
            pass


class _Abort(Exception):
    pass
