"""A square towel on a table, simulated with Newton's VBD solver (with self-contact) on Warp.

Units inside the simulator are centimetres (VBD is better conditioned there); the public methods take
and return metres in the table frame: ``x, y`` on the table top centred on the workspace, ``z`` up
from the table top.

Speed levers (defaults in :class:`ClothConfig`; measured in ``benchmarks/sapien_cloth_speed.py`` and
``docs/log.md``): an odd particle grid (folds along triangle edges); 1.67 ms substeps with
3 VBD iterations while the fingers hold the towel, so that it follows the fingers instead of
stretching behind them; frames with nothing held on a coarser schedule of their own (``free_*``) and
self-contact detected once per substep; the VBD colouring without
bending constraints; Warp graph capture of one frame of each schedule (on the CPU too: half the cost
of launching the kernels one by one); and settle detection on the 98th percentile of particle speed.

The gripper is kinematic: grasped particles get zero mass and follow the gripper target, written
by a kernel inside the captured frame, so one graph serves every held phase of a fold (free frames
have a graph of their own when the free schedule differs, as at the defaults; otherwise they replay
the held one).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

__all__ = ["ClothConfig", "ClothHealth", "NewtonTowel"]

CM = 100.0  # simulator units per metre
_DETECTION = {"pre_init": "PRE_INIT", "pre_post_init": "PRE_POST_INIT"}  # Newton's CollisionFrequencyType names
# the settings of a frame's step schedule; each has a ``free_`` twin for frames with nothing grasped
_SCHEDULE = ("substeps_per_frame", "iterations", "self_contact_detection")
MAX_GRASPED = 64


@dataclass(frozen=True)
class ClothConfig:
    """Towel material and solver settings (lengths in metres, times in seconds)."""

    size: float = 0.30
    particles_per_side: int = 11  # grid vertices per side; every cell also has a centre vertex
    mass: float = 0.06  # kg, a small cotton towel
    substep: float = 1.0 / 600.0
    substeps_per_frame: int = 20  # one frame: 33 ms
    iterations: int = 3
    # frames with nothing grasped (the fall after a release, the settle, resets) are stepped with their
    # own substeps and iterations: nothing pulls on the cloth then, so 3.33 ms x 4 (the held frames'
    # small substeps are there for the fingers' pull); with self-contact detected once per substep this
    # takes ~0.8x the time per fold of the held schedule throughout, and the layered goals repeat at
    # least as often (docs/log.md)
    free_substeps_per_frame: int = 10
    free_iterations: int = 4
    self_contact_margin: float = 0.0025
    self_contact_gap: float = 0.00125
    particle_radius: float = 0.002
    contact_exclusion_cells: float = 0.5  # self-contact ignored between particles this close (cells) at rest
    contact_filter_rings: int = 1  # self-contact ignored between elements this many mesh rings apart
    # when self-contact is detected in a substep: "pre_post_init" (before and after the solver's
    # initialisation) or "pre_init" (once, before it); the first for held frames, the second for free ones
    self_contact_detection: str = "pre_init"
    free_self_contact_detection: str = "pre_init"
    stretch_ke: float = 1.0e4
    area_ka: float = 1.0e4
    stretch_kd: float = 1.5e-2
    bend_ke: float = 5.0
    bend_kd: float = 0.5
    table_ke: float = 1.0e5
    table_kd: float = 10.0
    contact_ke: float = 1.0e4  # particle contact stiffness (VBD's soft_contact_ke)
    contact_kd: float = 10.0
    table_mu: float = 2.5  # the VBD friction of cloth on the table is sqrt(table_mu * self_mu)
    self_mu: float = 0.4
    settle_speed: float = 0.01  # m/s, 98th percentile of particle speed
    settle_min: float = 0.1
    settle_max: float = 0.3
    device: str | None = None  # Warp device; None: CUDA where present, else CPU

    def __post_init__(self) -> None:
        if not (isinstance(self.particles_per_side, int) and self.particles_per_side >= 5):
            raise ValueError(f"particles_per_side must be an int >= 5, got {self.particles_per_side!r}")
        if self.particles_per_side % 2 == 0:
            raise ValueError(
                f"particles_per_side must be odd (so that the centre lines are mesh edges), got {self.particles_per_side}"
            )
        for name in ("self_contact_detection", "free_self_contact_detection"):
            if getattr(self, name) not in _DETECTION:
                raise ValueError(f"{name} must be one of {sorted(_DETECTION)}, got {getattr(self, name)!r}")
        for name in ("substeps_per_frame", "free_substeps_per_frame"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 2 and value % 2 == 0):
                raise ValueError(f"{name} must be an even int >= 2 (state buffers swap), got {value!r}")
        for name in ("iterations", "free_iterations"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        for name in ("size", "mass", "substep", "self_contact_margin", "particle_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ClothConfig.{name} must be a positive number, got {value!r}")

    @property
    def frame_dt(self) -> float:
        return self.substep * self.substeps_per_frame

    def schedule(self, held: bool) -> tuple[int, int, str]:
        """Substeps per frame, VBD iterations and self-contact detection of a held (or free) frame."""
        return tuple(getattr(self, name if held else f"free_{name}") for name in _SCHEDULE)

    @classmethod
    def from_dict(cls, saved: dict[str, Any]) -> "ClothConfig":
        """The config ``asdict`` wrote (in a state or a dataset's metadata); keys this version does
        not have, or lacks, are refused by name (such a file came from another foldrl version)."""
        known = {f.name for f in fields(cls)}
        unknown, missing = sorted(set(saved) - known), sorted(known - set(saved))
        if unknown or missing:
            raise ValueError(f"saved cloth settings do not match this version's ClothConfig: "
                             f"unknown keys {unknown}, missing keys {missing}")
        return cls(**saved)


@dataclass(frozen=True)
class ClothHealth:
    """Whether the simulated towel is still physical."""

    finite: bool
    max_speed: float  # m/s
    max_edge_stretch: float  # longest edge / rest length
    inside: bool  # every particle inside the allowed box

    @property
    def ok(self) -> bool:
        return self.finite and self.inside and self.max_speed < 20.0 and self.max_edge_stretch < 3.0


def crossed_grid(n: int, size: float) -> tuple[np.ndarray, np.ndarray]:
    """A square of ``n`` x ``n`` grid vertices plus one vertex at every cell's centre, four triangles per
    cell, centred on the origin: folds along the grid axes and along both diagonals all lie on mesh
    edges (a plain grid with one diagonal per cell puts creases of the other diagonal across
    triangles, and such a fold springs open)."""
    u = (np.arange(n) / (n - 1) - 0.5) * size
    gx, gy = np.meshgrid(u, u, indexing="xy")
    corners = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
    c = (u[:-1] + u[1:]) / 2
    cx, cy = np.meshgrid(c, c, indexing="xy")
    centres = np.stack([cx.ravel(), cy.ravel(), np.zeros((n - 1) ** 2)], axis=1)
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            v00, v10, v11, v01 = j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i
            m = n * n + j * (n - 1) + i
            tris += [(v00, v10, m), (v10, v11, m), (v11, v01, m), (v01, v00, m)]
    return np.concatenate([corners, centres]), np.asarray(tris, np.int64)


_KERNELS: dict[str, Any] = {}


def _kernels():
    """Warp kernels, defined on first use so that importing this module stays cheap."""
    if _KERNELS:
        return _KERNELS
    import warp as wp

    @wp.kernel
    def drive_grasp(
        alpha: float,
        inv_dt: float,
        count: wp.array(dtype=wp.int32),
        index: wp.array(dtype=wp.int32),
        offset: wp.array(dtype=wp.vec3),
        start: wp.array(dtype=wp.vec3),
        end: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.vec3),
        qd: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        if i >= count[0]:
            return
        target = start[0] + (end[0] - start[0]) * alpha + offset[i]
        p = index[i]
        qd[p] = (target - q[p]) * inv_dt
        q[p] = target

    _KERNELS["drive_grasp"] = drive_grasp
    return _KERNELS


class NewtonTowel:
    """The towel simulation. Build once; ``reset_flat`` or ``set_positions`` start an episode."""

    def __init__(self, config: ClothConfig | None = None) -> None:
        import warp as wp

        wp.config.quiet = True  # no banner, no per-module load lines (set before newton initialises warp)
        wp.config.log_level = wp.LOG_WARNING
        import newton

        self.config = cfg = config or ClothConfig()
        self._wp = wp
        self._newton = newton
        wp.init()
        self.device = wp.get_device(cfg.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
        n = cfg.particles_per_side
        cell = cfg.size * CM / (n - 1)
        with wp.ScopedDevice(self.device):
            builder = newton.ModelBuilder(gravity=(0.0, 0.0, -981.0))
            ground = builder.default_shape_cfg.copy()
            ground.ke, ground.kd, ground.mu = cfg.table_ke, cfg.table_kd, cfg.table_mu
            builder.add_ground_plane(cfg=ground)
            vertices, triangles = crossed_grid(n, cfg.size * CM)
            builder.add_cloth_mesh(
                pos=wp.vec3(0.0, 0.0, cfg.particle_radius * CM),
                rot=wp.quat_identity(),
                scale=1.0,
                vel=wp.vec3(0.0, 0.0, 0.0),
                vertices=[wp.vec3(*v) for v in vertices],
                indices=triangles.reshape(-1).tolist(),
                density=cfg.mass / (cfg.size * CM) ** 2,
                tri_ke=cfg.stretch_ke,
                tri_ka=cfg.area_ka,
                tri_kd=cfg.stretch_kd,
                edge_ke=cfg.bend_ke,
                edge_kd=cfg.bend_kd,
                particle_radius=cfg.particle_radius * CM,
            )
            builder.color(include_bending=False)
            self.model = model = builder.finalize(requires_grad=False)
            model.soft_contact_ke = cfg.contact_ke
            model.soft_contact_kd = cfg.contact_kd
            model.soft_contact_mu = cfg.self_mu
            slot = newton.solvers.SolverBase.CollisionSlot
            freq = newton.solvers.SolverBase.CollisionFrequencyType
            self.solver = newton.solvers.SolverVBD(
                model,
                iterations=cfg.iterations,
                particle_enable_self_contact=True,
                particle_self_contact_margin=cfg.self_contact_margin * CM,
                particle_self_contact_gap=cfg.self_contact_gap * CM,
                particle_topological_contact_filter_threshold=cfg.contact_filter_rings,
                particle_rest_shape_contact_exclusion_radius=cfg.contact_exclusion_cells * cell,
                particle_vertex_contact_buffer_size=16,
                particle_edge_contact_buffer_size=20,
                particle_enable_tile_solve=False,
                collision_frequency_type={slot.SOFT_SELF_CONTACT: getattr(freq, _DETECTION[cfg.self_contact_detection])},
            )  # the iterations and detection of each schedule are set as its frame is captured
            self.pipeline = newton.CollisionPipeline(model)
            self.contacts = self.pipeline.contacts()
            self.state_0 = model.state()
            self.state_1 = model.state()
            self.control = model.control()
            self._grasp_count = wp.zeros(1, dtype=wp.int32)
            self._grasp_index = wp.zeros(MAX_GRASPED, dtype=wp.int32)
            self._grasp_offset = wp.zeros(MAX_GRASPED, dtype=wp.vec3)
            self._grasp_start = wp.zeros(1, dtype=wp.vec3)
            self._grasp_end = wp.zeros(1, dtype=wp.vec3)
        self.rest = self.state_0.particle_q.numpy().astype(np.float64) / CM
        self.rest[:, 2] = 0.0
        self.triangles = model.tri_indices.numpy().astype(np.int64)
        self.edges = self._unique_edges(self.triangles)
        rest_len = np.linalg.norm(self.rest[self.edges[:, 0]] - self.rest[self.edges[:, 1]], axis=1)
        self._rest_edge_len = rest_len
        self.grid_uv = (self.rest[:, :2] - self.rest[:, :2].min(axis=0)) / cfg.size
        self._mass = model.particle_mass.numpy().copy()
        self._inv_mass = model.particle_inv_mass.numpy().copy()
        self._grasped = np.zeros(0, np.int64)
        self._grasp_offsets0 = np.zeros((0, 3))
        self._gripper_at = np.zeros(3)
        # the longest edge over its rest length seen while something was grasped, since the last grasp:
        # a quality measure of the carry (few VBD iterations under-resolve the pull of the fingers)
        self.carry_stretch = 1.0
        self.time = 0.0
        self._graphs: dict[bool, Any] = {}
        self._capture()

    # ------------------------------------------------------------------ simulation
    @staticmethod
    def _unique_edges(triangles: np.ndarray) -> np.ndarray:
        e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
        return np.unique(np.sort(e, axis=1), axis=0)

    def _simulate_frame(self, held: bool) -> None:
        """One frame of substeps: the held schedule drives the grasped particles, the free one does not."""
        wp = self._wp
        cfg = self.config
        k, self.solver.iterations, detection = cfg.schedule(held)
        dt = cfg.substep if k == cfg.substeps_per_frame else cfg.frame_dt / k  # the configured substep exactly
        freq = self._newton.solvers.SolverBase.CollisionFrequencyType
        self.solver.set_collision_frequency(
            collision_frequency_type={self._newton.solvers.SolverBase.CollisionSlot.SOFT_SELF_CONTACT:
                                      getattr(freq, _DETECTION[detection])}
        )
        drive = _kernels()["drive_grasp"]
        for i in range(k):
            if held:
                wp.launch(
                    drive,
                    dim=MAX_GRASPED,
                    inputs=[
                        (i + 1) / k,
                        1.0 / dt,
                        self._grasp_count,
                        self._grasp_index,
                        self._grasp_offset,
                        self._grasp_start,
                        self._grasp_end,
                        self.state_0.particle_q,
                        self.state_0.particle_qd,
                    ],
                )
            self.state_0.clear_forces()
            self.pipeline.collide(self.state_0, self.contacts)
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, dt)
            self.state_0, self.state_1 = self.state_1, self.state_0

    def _capture(self) -> None:
        """Record one frame of each schedule as a Warp graph (the solver's loops are unrolled at capture)."""
        wp = self._wp
        self._graphs = {}
        with wp.ScopedDevice(self.device):
            self.solver.rebuild_bvh(self.state_0)
            same = self.config.schedule(True) == self.config.schedule(False)
            for held in (True,) if same else (True, False):
                with wp.ScopedCapture() as capture:
                    self._simulate_frame(held)
                self._graphs[held] = capture.graph
            if same:  # the grasp drive moves nothing with nothing grasped
                self._graphs[False] = self._graphs[True]

    def frame(self, gripper_to: np.ndarray | None = None, grasp_rotation: np.ndarray | None = None) -> None:
        """Advance one frame (``config.frame_dt`` s); grasped particles move linearly to ``gripper_to`` (m),
        their offsets from the gripper turned by ``grasp_rotation`` (3x3, relative to the grasp's start):
        cloth pinched between fingers pivots about the finger line as a flap turns over."""
        wp = self._wp
        if grasp_rotation is not None and self._grasped.size:
            off = np.zeros((MAX_GRASPED, 3), np.float32)
            off[: self._grasped.size] = self._grasp_offsets0 @ np.asarray(grasp_rotation, np.float64).T
            self._grasp_offset.assign(off)
        target = self._gripper_at if gripper_to is None else np.asarray(gripper_to, np.float64).copy()
        self._grasp_start.assign(np.asarray([self._gripper_at * CM], np.float32))
        self._grasp_end.assign(np.asarray([target * CM], np.float32))
        self._gripper_at = target
        with wp.ScopedDevice(self.device):
            self.solver.rebuild_bvh(self.state_0)
            wp.capture_launch(self._graphs[bool(self._grasped.size)])
        self.time += self.config.frame_dt
        if self._grasped.size:
            self.carry_stretch = max(self.carry_stretch, self.edge_stretch())

    def settle(self, on_frame=None) -> float:
        """Step until the towel rests (98th percentile speed below the threshold) or the cap; seconds
        simulated. ``on_frame()`` (optional) runs after every frame."""
        cfg = self.config
        t = 0.0
        while t < cfg.settle_max:
            self.frame()
            t += cfg.frame_dt
            if on_frame is not None:
                on_frame()
            if t >= cfg.settle_min and np.percentile(self.speeds(), 98) < cfg.settle_speed:
                break
        return t

    # ------------------------------------------------------------------ grasp
    def grasp(self, point: np.ndarray, radius: float, depth: float = 0.006) -> int:
        """Attach the particles within ``radius`` (xy) of ``point`` that lie no more than ``depth`` below
        it to the gripper at ``point``; returns how many were grasped.

        ``point`` is the cloth's surface where the fingers close (the top layer under the pick), so every
        layer within ``depth`` under it is pinched. Particles above it (a flap corner still standing up
        beside the pick) do not move the cut: measuring "below the topmost particle nearby" instead let
        one raised particle exclude the layers under the fingers, and a second fold then lifted a single
        particle (seen in the double straight's second fold)."""
        q = self.positions()
        d = np.linalg.norm(q[:, :2] - np.asarray(point[:2]), axis=1)
        near = np.flatnonzero(d <= radius)
        if near.size == 0:
            near = np.array([int(np.argmin(d))])
        picked = near[q[near, 2] >= float(point[2]) - depth]
        if picked.size == 0:  # everything near lies deeper than the point: the top of it
            picked = near[[int(np.argmax(q[near, 2]))]]
        picked = picked[np.argsort(d[picked])][:MAX_GRASPED]
        self._gripper_at = np.asarray(point, np.float64).copy()
        offsets = (q[picked] - self._gripper_at) * CM
        self._set_grasp(picked, offsets)
        self.carry_stretch = 1.0
        return int(picked.size)

    def release(self) -> None:
        self._set_grasp(np.zeros(0, np.int64), np.zeros((0, 3)))

    def _set_grasp(self, picked: np.ndarray, offsets: np.ndarray) -> None:
        mass, inv = self._mass.copy(), self._inv_mass.copy()
        mass[picked] = 0.0
        inv[picked] = 0.0
        self.model.particle_mass.assign(mass.astype(np.float32))
        self.model.particle_inv_mass.assign(inv.astype(np.float32))
        index = np.zeros(MAX_GRASPED, np.int32)
        index[: picked.size] = picked
        off = np.zeros((MAX_GRASPED, 3), np.float32)
        off[: picked.size] = offsets
        self._grasp_index.assign(index)
        self._grasp_offset.assign(off)
        self._grasp_count.assign(np.asarray([picked.size], np.int32))
        self._grasp_offsets0 = np.asarray(offsets, np.float64).reshape(-1, 3)
        if picked.size == 0:  # released particles start at rest
            qd = self.state_0.particle_qd.numpy()
            qd[self._grasped] = 0.0
            self.state_0.particle_qd.assign(qd)
        self._grasped = picked

    @property
    def grasped(self) -> np.ndarray:
        return self._grasped.copy()

    # ------------------------------------------------------------------ state
    def positions(self) -> np.ndarray:
        """Particle positions, metres, ``[N, 3]``."""
        return self.state_0.particle_q.numpy().astype(np.float64) / CM

    def speeds(self) -> np.ndarray:
        return np.linalg.norm(self.state_0.particle_qd.numpy(), axis=1) / CM

    def set_positions(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        q = np.asarray(q, np.float64)
        if q.shape != self.rest.shape:
            raise ValueError(f"towel state has {q.shape} positions, this towel has {self.rest.shape}")
        self.release()
        for state in (self.state_0, self.state_1):
            state.particle_q.assign((q * CM).astype(np.float32))
            state.particle_qd.assign(np.zeros_like(q, np.float32) if qd is None else (qd * CM).astype(np.float32))

    def reset_flat(self, angle: float = 0.0, offset=(0.0, 0.0)) -> None:
        c, s = math.cos(angle), math.sin(angle)
        q = self.rest.copy()
        q[:, :2] = q[:, :2] @ np.array([[c, -s], [s, c]]).T + np.asarray(offset)
        q[:, 2] = self.config.particle_radius
        self.set_positions(q)
        self.time = 0.0

    def edge_stretch(self, q: np.ndarray | None = None) -> float:
        """The longest mesh edge over its rest length, now (or for positions ``q``, metres)."""
        q = self.positions() if q is None else q
        return float((np.linalg.norm(q[self.edges[:, 0]] - q[self.edges[:, 1]], axis=1) / self._rest_edge_len).max())

    def health(self, box_half: float, height: float = 0.6) -> ClothHealth:
        q = self.positions()
        finite = bool(np.isfinite(q).all())
        if not finite:
            return ClothHealth(False, math.inf, math.inf, False)
        inside = bool((np.abs(q[:, :2]) <= box_half).all() and (q[:, 2] > -0.01).all() and (q[:, 2] < height).all())
        speed = self.speeds()
        return ClothHealth(finite, float(speed.max()), self.edge_stretch(q), inside)

    def get_state(self) -> dict[str, Any]:
        return {
            "q": self.positions(),
            "qd": self.state_0.particle_qd.numpy().astype(np.float64) / CM,
            "config": asdict(self.config),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.set_positions(state["q"], state.get("qd"))
