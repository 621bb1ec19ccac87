"""The physical backend: a SAPIEN 3 Panda folds a Newton VBD towel; observations from the wrist camera.

One ``step`` is the robot's whole fold primitive, planned first and executed only if every pose of it
is reachable:

1. the pick pixel snaps to the nearest fabric pixel of the last observation (as on the real robot);
2. the wrist camera's ray through that pixel meets the towel mesh: the 3-D pick point;
3. IK (SAPIEN's pinocchio model) for a top-down grasp with the hand turned to the fold direction:
   pre-grasp above the point, descend, close, lift and carry along a half-circle about the crease
   for ``distance`` metres, lower, open, retract, back to the observation pose;
4. while grasped, the particles under the closed fingers follow the TCP (kinematic attachment);
   after the release the towel settles until at rest (speed threshold, with a time cap).

Unreachable poses or IK failures come back as ``FoldStatus.UNREACHABLE`` (nothing moved). A place
point outside the table comes back as ``OUT_OF_WORKSPACE``. A simulation that turns non-finite,
explodes or leaves the table comes back as ``SIM_UNSTABLE``: the towel is put back flat (jittered) so
that collection goes on, and the transition is flagged by its status.

The cloth does not collide with the arm (only with the table and itself); the free-space parts of
the motion are robot-only kinematics while the towel lies still.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import asdict
from typing import Any, Callable

import numpy as np

from envs.appearance import snap_to_fabric
from envs.base import FoldEnv, FoldStatus, ResetMode
from envs.newton_cloth import ClothConfig, NewtonTowel
from envs.sapien_scene import FINGER_OPEN, PandaClothScene

__all__ = ["SapienClothFoldEnv"]

PRE_GRASP_HEIGHT = 0.08  # m above the pick point
GRASP_RADIUS = 0.016  # m, the fingers' footprint on the towel
RELEASE_HEIGHT = 0.012  # m above the place point's surface
SOFT_RESET_HEIGHT = 0.22  # m, the fixed drop height of a soft reset
TABLE_HALF = 0.30  # m, the table (and the allowed place points) around the workspace centre


class _Stopped(Exception):
    """Raised inside a motion when ``stop_request`` asks the robot to stop."""


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _min_jerk(a: float) -> float:
    return 10 * a**3 - 15 * a**4 + 6 * a**5


class SapienClothFoldEnv(FoldEnv):
    """SAPIEN Panda + Newton towel. Extra arguments: ``cloth`` (a :class:`ClothConfig` or dict),
    ``camera_height`` (m), ``overview_resolution`` (pixels of the overview camera, 0 for none),
    ``move_time`` (seconds of the carry for a 13 cm fold; longer folds take proportionally longer),
    ``lift_ratio`` (the carry's height over the crease per metre of fold, within 3-20 cm) and
    ``grasp_radius`` (m, the fingers' footprint on the towel)."""

    backend_name = "sapien"

    def __init__(
        self,
        *,
        cloth: ClothConfig | dict | None = None,
        camera_height: float = 0.45,
        overview_resolution: int = 0,
        move_time: float = 0.9,
        lift_ratio: float = 0.4,
        grasp_radius: float = GRASP_RADIUS,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if isinstance(cloth, dict):
            cloth = ClothConfig(**cloth)
        cloth = cloth or ClothConfig(size=self.towel_size)
        if abs(cloth.size - self.towel_size) > 1e-9:
            raise ValueError(f"cloth.size={cloth.size} differs from towel_size={self.towel_size}")
        if not (0.2 <= move_time <= 5.0):
            raise ValueError(f"move_time must be in [0.2, 5] s, got {move_time!r}")
        if not (0.1 <= lift_ratio <= 1.0):
            raise ValueError(f"lift_ratio must be in [0.1, 1], got {lift_ratio!r}")
        if not (0.005 <= grasp_radius <= 0.05):
            raise ValueError(f"grasp_radius must be in [0.005, 0.05] m, got {grasp_radius!r}")
        self.move_time = float(move_time)
        self.lift_ratio = float(lift_ratio)
        self.grasp_radius = float(grasp_radius)
        self.towel = NewtonTowel(cloth)
        self.scene = PandaClothScene(self.camera, camera_height=camera_height, overview_resolution=overview_resolution)
        self.timings: dict[str, float] = defaultdict(float)  # seconds spent per part, since construction
        self.events: dict[str, int] = defaultdict(int)
        self.recording: list[dict[str, np.ndarray]] | None = None
        self._last_mask: np.ndarray | None = None
        # polled every simulated frame; when it returns True the running fold stops (FoldStatus.ABORTED)
        self.stop_request: Callable[[], bool] | None = None
        self.towel.reset_flat()

    def physical_settings(self) -> dict[str, Any]:
        return {
            "cloth": asdict(self.towel.config),
            "move_time": self.move_time,
            "lift_ratio": self.lift_ratio,
            "grasp_radius": self.grasp_radius,
            "camera_height": self.scene.camera_height,
        }

    # ------------------------------------------------------------------ recording
    def start_recording(self) -> None:
        """Keep a picture of every simulated frame (wrist camera, and overview when built) until stopped."""
        self.recording = []

    def stop_recording(self) -> list[dict[str, np.ndarray]]:
        frames, self.recording = self.recording or [], None
        return frames

    def _on_frame(self) -> None:
        """Called after every simulated frame: stop when asked to (``stop_request``), record when recording."""
        if self.stop_request is not None and self.stop_request():
            raise _Stopped
        if self.recording is None:
            return
        self._update_towel_mesh()
        frame = {"wrist": self.scene.wrist_image()}
        if self.scene.overview_camera is not None:
            frame["overview"] = self.scene.overview_image()
        self.recording.append(frame)

    # ------------------------------------------------------------------ helpers
    def _timed(self, key: str, t0: float) -> None:
        self.timings[key] += time.perf_counter() - t0

    def _update_towel_mesh(self) -> None:
        self.scene.set_towel(self.towel.positions(), self.towel.triangles, self.towel.grid_uv)

    def _surface_point(self, row: float, col: float) -> np.ndarray | None:
        """The first towel point on the wrist camera's ray through a pixel (observation pose)."""
        origin, direction = self.scene.pixel_ray(row, col)
        q = self.towel.positions()
        tri = self.towel.triangles
        v0, v1, v2 = q[tri[:, 0]], q[tri[:, 1]], q[tri[:, 2]]
        e1, e2 = v1 - v0, v2 - v0
        p = np.cross(direction, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        qv = np.cross(s, e1)
        v = (qv @ direction) * inv
        t = np.einsum("ij,ij->i", e2, qv) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if not hit.any():
            return None
        return origin + direction * t[hit].min()

    def _snap_to_fabric(self, pick_xy) -> tuple[float, float] | None:
        if self._last_mask is None:
            return None
        snapped = snap_to_fabric(self._last_mask, *self.camera.world_to_pixel(*pick_xy))
        if snapped is None:
            return None
        row, col, moved = snapped
        self.events["snapped_picks"] += int(moved)
        return row, col

    def _plan(self, waypoints: list[tuple[np.ndarray, float]], seed: np.ndarray | None = None) -> list[np.ndarray] | None:
        """IK for a list of (TCP position, yaw), each seeded with the previous solution (the first with
        ``seed``, default the arm's current joints); ``None`` if any pose is unreachable."""
        t0 = time.perf_counter()
        seed = self.scene.qpos if seed is None else seed
        plan = []
        for point, yaw in waypoints:
            q = self.scene.solve_ik(self.scene.grasp_pose(point, yaw), seed)
            if q is None:
                self._timed("ik", t0)
                return None
            plan.append(q)
            seed = q
        self._timed("ik", t0)
        return plan

    def _move_free(self, q_from: np.ndarray, q_to: np.ndarray, gripper: float, seconds: float) -> None:
        """Joint-space minimum-jerk motion of the arm with the towel at rest (robot kinematics only)."""
        frames = max(1, int(round(seconds / self.towel.config.frame_dt)))
        for i in range(1, frames + 1):
            a = _min_jerk(i / frames)
            self.scene.set_qpos(q_from + (q_to - q_from) * a, gripper)
            self._on_frame()

    def _carry(self, plan: list[np.ndarray], path: list[np.ndarray], gripper: float, turns=None) -> None:
        """Follow a TCP path with the towel simulated, the grasp moving (and, with ``turns``, pivoting) with the TCP."""
        for i, (q, point) in enumerate(zip(plan, path)):
            self.scene.set_qpos(q, gripper)
            t0 = time.perf_counter()
            self.towel.frame(point, None if turns is None else turns[i])
            self._timed("cloth", t0)
            self._on_frame()

    def _settle(self) -> None:
        t0 = time.perf_counter()
        self.towel.settle(on_frame=self._on_frame)
        self._timed("settle", t0)

    def _check_health(self) -> bool:
        health = self.towel.health(box_half=TABLE_HALF + 0.05)
        if health.ok:
            return True
        self.events["sim_unstable"] += 1
        self.towel.reset_flat(*self._flat_pose(jittered=True))
        self.scene.set_qpos(self.scene.observation_qpos, FINGER_OPEN)
        return False

    def _flat_pose(self, jittered: bool) -> tuple[float, tuple[float, float]]:
        if not jittered:
            return 0.0, (0.0, 0.0)
        angle = math.radians(self._rng.uniform(-self.flat_jitter_deg, self.flat_jitter_deg))
        offset = self._rng.uniform(-self.flat_jitter_m, self.flat_jitter_m, size=2)
        return angle, (float(offset[0]), float(offset[1]))

    # ------------------------------------------------------------------ the fold primitive
    def _carry_path(self, pick: np.ndarray, place_xy: np.ndarray, lift: float, move_time: float):
        """TCP positions, one per frame: the picked point travels on an arc over the crease (the
        bisector of pick and place) and comes down just above the place point's surface. Also the
        rotation of the pinched cloth per frame: it pivots in the fingers about the horizontal axis
        across the fold, by the angle the arc has turned about the crease (0 -> 180 deg)."""
        frame_dt = self.towel.config.frame_dt
        q = self.towel.positions()
        near_place = np.linalg.norm(q[:, :2] - place_xy, axis=1) < 0.03
        landing_z = float(q[near_place, 2].max()) if near_place.any() else 0.0
        end = np.array([place_xy[0], place_xy[1], max(landing_z, 0.0) + RELEASE_HEIGHT])
        u = np.append(place_xy - pick[:2], 0.0)
        u /= max(float(np.linalg.norm(u)), 1e-12)
        axis = np.cross([0.0, 0.0, 1.0], u)
        crease = 0.5 * (pick + end)
        frames = max(2, int(round(move_time / frame_dt)))
        path, turns = [], []
        for i in range(1, frames + 1):
            s = _min_jerk(i / frames)
            point = pick + (end - pick) * (0.5 * (1.0 - math.cos(math.pi * s)))
            point[2] = pick[2] + (end[2] - pick[2]) * s + lift * math.sin(math.pi * s)
            path.append(point)
            rel = point - crease
            turns.append(_rotation(axis, math.atan2(rel[2], -(rel @ u))))
        return path, turns

    def _pick_and_place(self, pick: np.ndarray, place_xy: np.ndarray, yaw: float, lift: float, move_time: float) -> FoldStatus:
        """Grasp at ``pick`` (3-D), carry along a half circle to ``place_xy``, release, settle."""
        path, turns = self._carry_path(pick, place_xy, lift, move_time)
        above_pick = pick + np.array([0.0, 0.0, PRE_GRASP_HEIGHT])
        above_place = path[-1] + np.array([0.0, 0.0, PRE_GRASP_HEIGHT])
        approach = self._plan([(above_pick, yaw), (pick, yaw)])
        if approach is None:
            return FoldStatus.UNREACHABLE
        carry = self._plan([(p, yaw) for p in path])
        if carry is None:
            return FoldStatus.UNREACHABLE
        retract = self._plan([(above_place, yaw)], seed=carry[-1])
        if retract is None:
            return FoldStatus.UNREACHABLE
        t0 = time.perf_counter()
        obs_q = self.scene.observation_qpos
        self._move_free(self.scene.qpos, approach[0], FINGER_OPEN, 0.6)
        self._move_free(approach[0], approach[1], FINGER_OPEN, 0.3)
        self._move_free(approach[1], approach[1], 0.0, 0.2)  # close the fingers
        self._timed("robot", t0)
        grasped = self.towel.grasp(pick, self.grasp_radius)
        if grasped == 0:
            return FoldStatus.GRASP_FAILED
        self._carry(carry, path, 0.0, turns)
        self.towel.release()
        t0 = time.perf_counter()
        self.scene.set_qpos(carry[-1], FINGER_OPEN)
        self._timed("robot", t0)
        self._settle()
        t0 = time.perf_counter()
        self._move_free(carry[-1], retract[0], FINGER_OPEN, 0.3)
        self._move_free(retract[0], obs_q, FINGER_OPEN, 0.6)
        self._timed("robot", t0)
        return FoldStatus.OK if self._check_health() else FoldStatus.SIM_UNSTABLE

    def _fabric_fold(self, pick_xy, angle: float, distance: float) -> FoldStatus:
        t_start = time.perf_counter()
        try:
            snapped = self._snap_to_fabric(pick_xy)
            if snapped is None:
                return FoldStatus.NO_OP
            point = self._surface_point(*snapped)
            if point is None:  # on the mask but between the mesh's triangles: the nearest particle's top
                x, y = self.camera.pixel_to_world(*snapped)
                q = self.towel.positions()
                point = q[int(np.argmin(np.hypot(q[:, 0] - x, q[:, 1] - y)))].copy()
            u = np.array([math.cos(angle), math.sin(angle)])
            place = point[:2] + distance * u
            if np.abs(place).max() > TABLE_HALF:
                return FoldStatus.OUT_OF_WORKSPACE
            if distance < 1e-3:
                return FoldStatus.NO_OP
            lift = min(0.2, max(0.03, self.lift_ratio * distance))
            move_time = self.move_time * min(1.6, max(0.7, distance / 0.13) ** 0.5)
            try:
                return self._pick_and_place(point, place, self._grasp_yaw(angle), lift, move_time)
            except _Stopped:
                return self._stopped()
        finally:
            self.timings["fold_total"] += time.perf_counter() - t_start
            self.events["folds"] += 1

    def _stopped(self) -> FoldStatus:
        """The arm stops where it is and lets go; the towel falls and settles, the arm returns."""
        self.events["aborted"] += 1
        stop, self.stop_request = self.stop_request, None
        try:
            self.towel.release()
            self.scene.set_qpos(self.scene.qpos, FINGER_OPEN)
            self._settle()
            self.scene.set_qpos(self.scene.observation_qpos, FINGER_OPEN)
        finally:
            self.stop_request = stop
        return FoldStatus.ABORTED if self._check_health() else FoldStatus.SIM_UNSTABLE

    def _grasp_yaw(self, angle: float) -> float:
        """Hand yaw for a fold direction: fingers across the fold, the equivalent half turn nearest the
        observation pose's yaw (pi/2) so that the wrist does not wind up."""
        return (angle + math.pi / 2) % math.pi

    # ------------------------------------------------------------------ resets
    def _soft_reset(self) -> None:
        """Grasp the towel near its centre, lift to a fixed height, drop, settle."""
        q = self.towel.positions()
        centre = q[:, :2].mean(axis=0)
        jitter = self._rng.normal(0.0, 0.02, size=2)
        target = centre + np.clip(jitter, -0.04, 0.04)
        k = int(np.argmin(np.linalg.norm(q[:, :2] - target, axis=1)))
        pick = q[k].copy()
        yaw = float(self._rng.uniform(0.0, math.pi))
        frame_dt = self.towel.config.frame_dt
        lift_frames = int(round(0.8 / frame_dt))
        sway = np.append(self._rng.normal(0.0, 0.03, size=2), 0.0)
        top = np.array([pick[0], pick[1], SOFT_RESET_HEIGHT])
        path = [pick + (top - pick) * _min_jerk(i / lift_frames) + sway * math.sin(math.pi * i / lift_frames)
                for i in range(1, lift_frames + 1)]
        path += [top] * int(round(0.3 / frame_dt))  # hang still before the drop
        self.towel.grasp(pick, self.grasp_radius)
        plan = self._plan([(p, yaw) for p in path])
        t0 = time.perf_counter()
        for i, point in enumerate(path):
            if plan is not None:
                self.scene.set_qpos(plan[i], 0.0)
            self.towel.frame(point)
            self._on_frame()
        self.towel.release()
        for _ in range(int(round(0.35 / frame_dt))):  # the fall
            self.towel.frame()
            self._on_frame()
        self._timed("soft_reset", t0)
        self._settle()
        self.scene.set_qpos(self.scene.observation_qpos, FINGER_OPEN)
        # keep the dropped towel on the table: recentre if it landed off the workspace
        q = self.towel.positions()
        shift = -q[:, :2].mean(axis=0)
        if np.abs(shift).max() > 0.05:
            q[:, :2] += shift
            self.towel.set_positions(q)

    def _fabric_reset(self, mode: ResetMode) -> None:
        self.scene.set_qpos(self.scene.observation_qpos, FINGER_OPEN)
        if mode is ResetMode.FLAT:
            self.towel.reset_flat(*self._flat_pose(jittered=False))
        elif mode is ResetMode.FLAT_JITTERED:
            self.towel.reset_flat(*self._flat_pose(jittered=True))
        elif mode is ResetMode.SOFT:
            # from the flat towel, so that the drop depends on the env's random state alone, not on the
            # pile the episode before left (collection seeds each episode on its own)
            self.towel.reset_flat(*self._flat_pose(jittered=False))
            try:
                self._soft_reset()
            except _Stopped:
                self._stopped()
            if not self._check_health():
                self.events["soft_reset_recovered"] += 1
        else:  # pragma: no cover - KEEP never reaches the hook
            raise ValueError(f"unexpected reset mode {mode!r}")
        self.towel.settle()

    # ------------------------------------------------------------------ state and pictures
    def _fabric_state(self) -> dict[str, Any]:
        return {"towel": self.towel.get_state(), "qpos": self.scene.qpos.copy()}

    def _fabric_set_state(self, state: dict[str, Any]) -> None:
        saved, ours = asdict(ClothConfig.from_dict(state["towel"]["config"])), asdict(self.towel.config)
        if saved != ours:
            diff = ", ".join(f"{k} {saved[k]!r} (this env: {ours[k]!r})" for k in sorted(ours) if saved[k] != ours[k])
            raise ValueError(
                f"state was saved with other cloth settings (ClothConfig) than this env's: {diff}; build the env "
                "with cloth=ClothConfig.from_dict(state['fabric']['towel']['config']) to restore it"
            )
        self.towel.set_state(state["towel"])
        self.scene.set_qpos(np.asarray(state["qpos"], np.float64))

    def _render(self) -> np.ndarray:
        t0 = time.perf_counter()
        self._update_towel_mesh()
        pixels = self.scene.wrist_image()
        self._last_mask = self.fabric_colour.mask(pixels)
        self._timed("render", t0)
        return pixels

    def overview_image(self) -> np.ndarray:
        self._update_towel_mesh()
        return self.scene.overview_image()
