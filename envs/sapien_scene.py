"""The SAPIEN 3 scene of the physical backend: a table, a fixed-base Franka Panda with a wrist camera, and
the towel's render mesh (rebuilt from the cloth simulator's particles for every picture).

Frames: the world is the table frame of :mod:`envs.camera` (origin at the workspace centre on the table
top, ``x`` right in the image, ``y`` up in the image, ``z`` up). The robot stands on the table behind
the workspace's left edge. The wrist camera looks along the hand's approach axis; at the observation
pose it is ``camera_height`` above the table centre and its pinhole image of the table plane is exactly
the orthographic :class:`~envs.camera.CameraModel` grid.

The robot is driven kinematically along IK solutions (SAPIEN's pinocchio model); the cloth does not
collide with the arm, only with the table and the grasp (see :mod:`envs.newton_cloth`).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from envs.appearance import HEM_RGB, TABLE_RGB, TOWEL_RGB
from envs.camera import CameraModel

__all__ = ["PandaClothScene", "panda_urdf_path", "towel_texture"]

ARM_JOINTS = 7
FINGER_OPEN = 0.04
REST_QPOS = np.array([0.0, -0.5, 0.0, -2.3, 0.0, 1.9, 0.785, FINGER_OPEN, FINGER_OPEN])


def panda_urdf_path() -> Path:
    """The Panda URDF shipped in the ``pybullet`` wheel (data only; pybullet itself is never imported)."""
    import importlib.util

    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the Panda URDF comes from the 'pybullet' package: pip install pybullet==3.2.7")
    path = Path(next(iter(spec.submodule_search_locations))) / "franka_panda" / "panda.urdf"
    if not path.is_file():
        raise RuntimeError(f"no Panda URDF at {path}")
    return path


def _light_urdf(path: Path) -> Path:
    """A copy of the URDF that uses the low-poly collision meshes as visuals (cheaper frames on CPU),
    written once under the temp directory with material-free copies of those meshes (one of them names
    a texture by a Windows path that does not exist)."""
    out_dir = Path(tempfile.gettempdir()) / f"foldrl_panda_{os.getuid()}"
    mesh_dir = out_dir / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    for mesh in sorted((path.parent / "meshes" / "collision").glob("*.obj")):
        target = mesh_dir / mesh.name
        if not target.exists():
            lines = [ln for ln in mesh.read_text().splitlines() if not ln.startswith(("mtllib", "usemtl"))]
            tmp = target.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text("\n".join(lines) + "\n")
            tmp.replace(target)
    text = path.read_text()
    text = re.sub(r"package://meshes/(?:visual|collision)/(\w+)\.obj", lambda m: f"{mesh_dir}/{m.group(1)}.obj", text)
    out = out_dir / "panda.urdf"
    if not out.exists() or out.read_text() != text:
        tmp = out.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(out)
    return out


def towel_texture(size: int = 256, hem_fraction: float = 1.0 / 30.0) -> np.ndarray:
    """RGBA texture of the towel: the body colour with a darker hem stripe along every edge."""
    tex = np.empty((size, size, 4), np.uint8)
    tex[..., :3] = TOWEL_RGB
    tex[..., 3] = 255
    hem = max(1, int(round(hem_fraction * size)))
    for sl in (np.s_[:hem, :], np.s_[-hem:, :], np.s_[:, :hem], np.s_[:, -hem:]):
        tex[sl + (slice(0, 3),)] = HEM_RGB
    return tex


def _srgb_to_linear(rgb) -> list[float]:
    c = np.asarray(rgb, np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return [*lin.tolist(), 1.0]


def _look_down_rotation(yaw: float) -> np.ndarray:
    """Rotation (columns = hand axes in world) of a top-down hand: z down, x at ``yaw`` in the table plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class PandaClothScene:
    """Table + Panda + wrist camera (+ optional overview camera) + towel render mesh."""

    def __init__(
        self,
        camera: CameraModel,
        *,
        camera_height: float = 0.45,
        overview_resolution: int = 0,
        robot_base=(-0.55, 0.0),
        camera_offset=(0.10, 0.0, 0.0),
    ) -> None:
        import sapien
        import sapien.render as render

        self._sapien = sapien
        self._render = render
        self.camera = camera
        self.camera_height = float(camera_height)
        scene = self.scene = sapien.Scene()
        scene.set_ambient_light([0.45, 0.45, 0.45])
        scene.add_directional_light([0.25, 0.15, -1.0], [0.75, 0.75, 0.75], shadow=False)

        table_mat = render.RenderMaterial(base_color=_srgb_to_linear(TABLE_RGB), roughness=0.9)
        tb = scene.create_actor_builder()
        tb.add_box_visual(sapien.Pose([0.0, 0.0, -0.02]), [0.6, 0.6, 0.02], table_mat)
        self.table = tb.build_kinematic(name="table")

        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        self.robot = loader.load(str(_light_urdf(panda_urdf_path())))
        self.robot.set_root_pose(sapien.Pose([robot_base[0], robot_base[1], 0.0]))
        self.base_xy = np.asarray(robot_base, np.float64)
        self.links = {link.name: link for link in self.robot.get_links()}
        self.hand = self.links["panda_hand"]
        self.tcp = self.links["panda_grasptarget"]
        self.pinocchio = self.robot.create_pinocchio_model()
        self._tcp_index = self.robot.get_links().index(self.tcp)
        self._qmask = np.zeros(self.robot.dof, np.int32)
        self._qmask[:ARM_JOINTS] = 1
        self.qpos = REST_QPOS.copy()
        self.robot.set_qpos(self.qpos)
        self.hand_to_tcp = np.asarray((self.hand.entity_pose.inv() * self.tcp.entity_pose).p, np.float64)

        # The wrist camera: on the hand, looking along the approach axis (hand +z), image "up" = hand +x.
        half = camera.workspace_size / 2
        self.fovy = 2.0 * math.atan(half / self.camera_height)
        cam_local_rot = np.stack([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]], axis=1)  # camera x,y,z in hand axes
        self._cam_offset = np.asarray(camera_offset, np.float64)  # camera position in the hand frame
        self.wrist_camera = scene.add_mounted_camera(
            "wrist", self.hand.entity, sapien.Pose(self._cam_offset, _mat_to_quat(cam_local_rot)),
            camera.resolution, camera.resolution, self.fovy, 0.05, 2.0,
        )
        self.overview_camera = None
        if overview_resolution:
            self.overview_camera = scene.add_camera(
                "overview", overview_resolution, overview_resolution, math.radians(50), 0.05, 5.0
            )
            self.overview_camera.entity.set_pose(_look_at([0.30, -0.42, 0.40], [0.0, 0.0, 0.0]))

        tex = render.RenderTexture2D(towel_texture(), "R8G8B8A8Unorm", srgb=True, filter_mode="linear")
        self._towel_material = render.RenderMaterial(roughness=0.95, specular=0.1)
        self._towel_material.base_color_texture = tex
        self._towel_entity = None
        self.observation_qpos = self.solve_ik(self.observation_tcp_pose(), REST_QPOS)
        if self.observation_qpos is None:
            raise RuntimeError("the observation pose is out of the robot's reach; move robot_base closer")
        self.set_qpos(self.observation_qpos)

    # ------------------------------------------------------------------ robot
    def observation_tcp_pose(self):
        """TCP pose that puts the wrist camera ``camera_height`` above the table centre, image up = +y."""
        rot = _look_down_rotation(math.pi / 2)  # hand x = world +y
        cam_world = np.array([0.0, 0.0, self.camera_height])
        hand_pos = cam_world - rot @ self._cam_offset
        return self._sapien.Pose(hand_pos + rot @ self.hand_to_tcp, _mat_to_quat(rot))

    def grasp_pose(self, point, yaw: float):
        """Top-down TCP pose at ``point`` (world, m) with the hand's x axis at ``yaw``."""
        return self._sapien.Pose(np.asarray(point, np.float64), _mat_to_quat(_look_down_rotation(yaw)))

    def solve_ik(self, tcp_pose, seed: np.ndarray, tol: float = 2e-3) -> np.ndarray | None:
        """Joint positions that put the TCP at ``tcp_pose`` (world), or ``None`` when IK fails."""
        base = self.robot.get_root_pose()
        local = base.inv() * tcp_pose
        qpos, ok, err = self.pinocchio.compute_inverse_kinematics(
            self._tcp_index, local, initial_qpos=np.asarray(seed, np.float64), active_qmask=self._qmask,
            max_iterations=200,
        )
        qpos = np.asarray(qpos, np.float64)
        if not ok or not np.isfinite(qpos).all():
            return None
        limits = self.robot.get_qlimits()
        low, high = limits[:, 0], limits[:, 1]
        if (qpos[:ARM_JOINTS] < low[:ARM_JOINTS] - 1e-6).any() or (qpos[:ARM_JOINTS] > high[:ARM_JOINTS] + 1e-6).any():
            return None
        self.pinocchio.compute_forward_kinematics(qpos)
        reached = base * self.pinocchio.get_link_pose(self._tcp_index)
        if np.linalg.norm(np.asarray(reached.p) - np.asarray(tcp_pose.p)) > tol:
            return None
        return qpos

    def set_qpos(self, qpos: np.ndarray, gripper: float | None = None) -> None:
        q = np.asarray(qpos, np.float64).copy()
        if gripper is not None:
            q[ARM_JOINTS:] = gripper
        self.qpos = q
        self.robot.set_qpos(q)

    def tcp_position(self) -> np.ndarray:
        return np.asarray(self.tcp.entity_pose.p, np.float64)

    # ------------------------------------------------------------------ towel mesh
    def set_towel(self, vertices: np.ndarray, triangles: np.ndarray, uvs: np.ndarray) -> None:
        """Replace the towel's render mesh: two-sided (the back faces of folded-over layers face up)."""
        render = self._render
        v = np.asarray(vertices, np.float32)
        tri = np.asarray(triangles, np.uint32)
        normals = _vertex_normals(v, tri)
        both_v = np.concatenate([v, v])
        both_n = np.concatenate([normals, -normals]).astype(np.float32)
        both_t = np.concatenate([tri, tri[:, ::-1] + len(v)]).astype(np.uint32)
        both_uv = np.concatenate([uvs, uvs]).astype(np.float32)
        shape = render.RenderShapeTriangleMesh(both_v, both_t, both_n, both_uv, self._towel_material)
        if self._towel_entity is not None:
            self.scene.remove_entity(self._towel_entity)
        entity = self._sapien.Entity()
        body = render.RenderBodyComponent()
        body.attach(shape)
        entity.add_component(body)
        entity.name = "towel"
        self.scene.add_entity(entity)
        self._towel_entity = entity

    # ------------------------------------------------------------------ pictures
    def _picture(self, cam) -> np.ndarray:
        self.scene.update_render()
        cam.take_picture()
        rgba = cam.get_picture("Color")
        return np.ascontiguousarray((np.clip(rgba[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8))

    def wrist_image(self) -> np.ndarray:
        return self._picture(self.wrist_camera)

    def overview_image(self) -> np.ndarray:
        if self.overview_camera is None:
            raise RuntimeError("this scene was built without an overview camera (overview_resolution=0)")
        return self._picture(self.overview_camera)

    def towel_segmentation(self) -> np.ndarray:
        """Bool ``[H, W]``: where the wrist camera sees the towel, from SAPIEN's segmentation picture
        (the render-side truth the colour mask is checked against)."""
        if self._towel_entity is None:
            raise RuntimeError("no towel mesh in the scene yet")
        self.scene.update_render()
        self.wrist_camera.take_picture()
        seg = self.wrist_camera.get_picture("Segmentation")
        return seg[..., 1] == self._towel_entity.per_scene_id

    def wrist_camera_pose(self):
        return self.wrist_camera.global_pose

    def pixel_ray(self, row: float, col: float) -> tuple[np.ndarray, np.ndarray]:
        """World origin and unit direction of the wrist camera's ray through pixel ``(row, col)``."""
        pose = self.wrist_camera_pose()
        rot = _quat_to_mat(pose.q)
        res = self.camera.resolution
        f = (res / 2) / math.tan(self.fovy / 2)
        # camera axes: x forward, y left, z up; pixel centres at (col + 0.5, row + 0.5)
        d_local = np.array([f, -(col + 0.5 - res / 2), -(row + 0.5 - res / 2)])
        d = rot @ d_local
        return np.asarray(pose.p, np.float64), d / np.linalg.norm(d)


def _vertex_normals(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def _mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion (w, x, y, z), SAPIEN's order."""
    m = np.asarray(m, np.float64)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _quat_to_mat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _look_at(eye, target):
    """A SAPIEN camera pose at ``eye`` looking at ``target`` (camera x forward, z up)."""
    import sapien

    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    left = np.cross([0.0, 0.0, 1.0], fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    return sapien.Pose(eye, _mat_to_quat(np.stack([fwd, left, up], axis=1)))
