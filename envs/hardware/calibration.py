"""Camera calibration: raw camera pixels <-> the robot base frame's table plane, and the rectified
top-down observation the learner sees.

The camera sits on the hand; it is calibrated at the observation pose, where the server always
takes its pictures. A table-plane homography ``H`` maps a raw camera pixel ``(u, v)`` (OpenCV's
column, row) to base-frame ``(x, y)`` metres on the table (``z = table_z``). The *workspace* -- the
``size`` metre square the learner's :class:`~envs.camera.CameraModel` covers -- is placed in the base
frame by its centre and the yaw of its ``+x`` axis. :meth:`Calibration.rectify` warps every raw
frame to the ``resolution`` x ``resolution`` image of that square, so learner pixels map to the
table through the same conventions as in simulation.

The procedure (:func:`calibrate_charuco`, ``python -m envs.hardware.calibrate``): lay a printed
ChArUco board flat on the table, give the base-frame position of its first chessboard corner and
the yaw of its first row (e.g. by jogging the gripper tip onto two corners), take one picture at the
observation pose. The homography is fitted to the detected corners; the file records the fit's
reprojection error in millimetres and pixels.

The file is JSON (:meth:`Calibration.save` / :meth:`Calibration.load`). Client and server refuse a
calibration whose raw frame size or rectified resolution differs from their configuration.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from envs.camera import CameraModel

__all__ = ["Calibration", "CalibrationError", "calibrate_charuco", "charuco_board", "CALIBRATION_FORMAT"]

CALIBRATION_FORMAT = "foldrl-calibration"
CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """A calibration file that is broken or does not fit the configured camera/image size."""


@dataclass
class Calibration:
    frame_shape: tuple[int, int]  # raw camera frame (height, width) in pixels
    homography: list[list[float]]  # 3x3: raw pixel (u, v, 1) -> base (x, y, 1) on the table plane
    table_z: float  # base-frame height of the table top, metres
    resolution: int  # rectified observation size (pixels per side)
    workspace_size: float = 0.33  # metres per side of the rectified image
    workspace_centre: tuple[float, float] = (0.0, 0.0)  # base frame, metres
    workspace_yaw: float = 0.0  # radians: the workspace +x axis in the base frame
    reprojection_error_mm: float = 0.0
    reprojection_error_px: float = 0.0
    method: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    def __post_init__(self) -> None:
        self.frame_shape = tuple(int(v) for v in self.frame_shape)
        self.workspace_centre = tuple(float(v) for v in self.workspace_centre)
        h = np.asarray(self.homography, dtype=np.float64)
        if h.shape != (3, 3) or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-18:
            raise CalibrationError(f"homography must be an invertible finite 3x3 matrix, got {self.homography!r}")
        if len(self.frame_shape) != 2 or min(self.frame_shape) < 8:
            raise CalibrationError(f"frame_shape must be (height, width) >= 8 pixels, got {self.frame_shape!r}")
        CameraModel(resolution=self.resolution, workspace_size=self.workspace_size)  # validates both

    # ------------------------------------------------------------------ frames
    @property
    def camera(self) -> CameraModel:
        return CameraModel(resolution=self.resolution, workspace_size=self.workspace_size)

    def workspace_to_base(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.workspace_yaw), math.sin(self.workspace_yaw)
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return self.workspace_centre[0] + c * x - s * y, self.workspace_centre[1] + s * x + c * y

    def direction_to_base(self, angle: float) -> np.ndarray:
        """A fold angle (workspace convention of :mod:`envs.camera`) -> unit vector in the base frame."""
        a = angle + self.workspace_yaw
        return np.array([math.cos(a), math.sin(a)])

    def pixel_to_base(self, row: float, col: float) -> np.ndarray:
        """A rectified-image pixel -> base-frame point on the table, ``[x, y, table_z]``."""
        x, y = self.camera.pixel_to_world(row, col)
        bx, by = self.workspace_to_base(x, y)
        return np.array([float(bx), float(by), self.table_z])

    def _base_from_rectified(self) -> np.ndarray:
        """3x3: rectified pixel (col, row, 1) -> base (x, y, 1)."""
        p, half = self.workspace_size / self.resolution, self.workspace_size / 2
        ws_from_px = np.array([[p, 0.0, 0.5 * p - half], [0.0, -p, half - 0.5 * p], [0.0, 0.0, 1.0]])
        c, s = math.cos(self.workspace_yaw), math.sin(self.workspace_yaw)
        base_from_ws = np.array([[c, -s, self.workspace_centre[0]], [s, c, self.workspace_centre[1]], [0.0, 0.0, 1.0]])
        return base_from_ws @ ws_from_px

    def raw_from_rectified(self) -> np.ndarray:
        """3x3: rectified pixel (col, row, 1) -> raw camera pixel (u, v, 1)."""
        m = np.linalg.inv(np.asarray(self.homography, dtype=np.float64)) @ self._base_from_rectified()
        return m / m[2, 2]

    def check(self, frame_shape: tuple[int, ...] | None = None, resolution: int | None = None) -> None:
        """Refuse a camera frame size or an observation resolution this calibration was not made for."""
        if frame_shape is not None and tuple(frame_shape[:2]) != self.frame_shape:
            raise CalibrationError(
                f"the camera delivers {frame_shape[0]}x{frame_shape[1]} frames but the calibration was made for "
                f"{self.frame_shape[0]}x{self.frame_shape[1]}; calibrate again at this camera setting"
            )
        if resolution is not None and resolution != self.resolution:
            raise CalibrationError(
                f"configured image size {resolution}x{resolution} differs from the calibration's "
                f"{self.resolution}x{self.resolution}; calibrate again with --resolution={resolution}"
            )

    def rectify(self, frame: np.ndarray) -> np.ndarray:
        """A raw RGB camera frame -> the ``resolution`` x ``resolution`` top-down workspace image."""
        import cv2

        self.check(frame_shape=frame.shape)
        m = self.raw_from_rectified()
        size = (self.resolution, self.resolution)
        if frame.shape[:2] == size and np.allclose(m, np.eye(3), atol=1e-9):
            return np.ascontiguousarray(frame[..., :3], dtype=np.uint8)  # already the workspace image
        # sample with an anti-aliasing blur when the raw camera is much finer than the observation
        raw_per_px = math.sqrt(abs(np.linalg.det(m[:2, :2])))
        if raw_per_px > 1.5:
            frame = cv2.GaussianBlur(frame, (0, 0), 0.5 * raw_per_px)
        out = cv2.warpPerspective(frame[..., :3], m, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        return np.ascontiguousarray(out, dtype=np.uint8)

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        d = asdict(self)
        d["frame_shape"] = list(self.frame_shape)
        d["workspace_centre"] = list(self.workspace_centre)
        return {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **d}

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path) -> "Calibration":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist") from None
        except json.JSONDecodeError as err:
            raise CalibrationError(f"calibration file {path} is not JSON: {err}") from None
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"{path} is not a foldrl calibration file (format {d.get('format') if isinstance(d, dict) else None!r})")
        if d.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(f"{path} has calibration version {d.get('version')!r}; this code reads version {CALIBRATION_VERSION}")
        d = {k: v for k, v in d.items() if k not in ("format", "version")}
        try:
            return cls(**d)
        except TypeError as err:
            raise CalibrationError(f"{path}: {err}") from None

    @classmethod
    def exact(cls, camera: CameraModel, table_z: float = 0.0) -> "Calibration":
        """The calibration of a simulated camera that already renders the workspace grid exactly
        (base frame = workspace frame): raw pixels are rectified pixels."""
        p, half = camera.pixel_size, camera.workspace_size / 2
        h = [[p, 0.0, 0.5 * p - half], [0.0, -p, half - 0.5 * p], [0.0, 0.0, 1.0]]
        return cls(
            frame_shape=camera.shape, homography=h, table_z=table_z, resolution=camera.resolution,
            workspace_size=camera.workspace_size, method="exact (simulated camera)",
        )


# ---------------------------------------------------------------------- procedure
def charuco_board(squares: tuple[int, int] = (7, 5), square: float = 0.04, marker: float = 0.03, dictionary: str = "DICT_4X4_50"):
    import cv2

    if not (square > marker > 0):
        raise CalibrationError(f"ChArUco square ({square} m) must be larger than its marker ({marker} m), both positive")
    try:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    except AttributeError:
        raise CalibrationError(f"unknown ArUco dictionary {dictionary!r}") from None
    return cv2.aruco.CharucoBoard(tuple(int(v) for v in squares), float(square), float(marker), d)


def calibrate_charuco(
    frame: np.ndarray,
    *,
    board_origin: tuple[float, float],
    board_yaw: float,
    table_z: float,
    resolution: int,
    workspace_centre: tuple[float, float],
    workspace_yaw: float = 0.0,
    workspace_size: float = 0.33,
    squares: tuple[int, int] = (7, 5),
    square: float = 0.04,
    marker: float = 0.03,
    min_corners: int = 12,
) -> Calibration:
    """Fit the table-plane homography from one picture of a ChArUco board lying on the table.

    ``board_origin``: base-frame ``(x, y)`` of the board's first inner chessboard corner (OpenCV's
    corner 0, next to the printed image's top-left square); ``board_yaw``: the base-frame angle of
    the board's first row (corner 0 towards corner 1). The board's columns run clockwise from its
    rows seen from above (the printed image's "down")."""
    import cv2

    board = charuco_board(squares, square, marker)
    gray = cv2.cvtColor(np.ascontiguousarray(frame[..., :3]), cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    found = 0 if ids is None else len(ids)
    if found < min_corners:
        raise CalibrationError(
            f"found {found} ChArUco corners in the {frame.shape[0]}x{frame.shape[1]} frame, need >= {min_corners}: "
            "is the whole board in view, flat and lit?"
        )
    board_xy = board.getChessboardCorners()[ids.reshape(-1), :2].astype(np.float64)
    board_xy -= board.getChessboardCorners()[0, :2]  # relative to corner 0
    c, s = math.cos(board_yaw), math.sin(board_yaw)
    ex, ey = np.array([c, s]), np.array([s, -c])  # board rows, and its columns clockwise from them
    base = np.asarray(board_origin, dtype=np.float64) + board_xy[:, :1] * ex + board_xy[:, 1:2] * ey
    px = corners.reshape(-1, 2).astype(np.float64)
    h, _ = cv2.findHomography(px, base, 0)
    if h is None:
        raise CalibrationError("the homography fit failed (corners degenerate)")
    mapped = cv2.perspectiveTransform(px[None], h)[0]
    err_mm = float(np.sqrt(((mapped - base) ** 2).sum(axis=1).mean()) * 1000)
    back = cv2.perspectiveTransform(base[None], np.linalg.inv(h))[0]
    err_px = float(np.sqrt(((back - px) ** 2).sum(axis=1).mean()))
    return Calibration(
        frame_shape=frame.shape[:2], homography=h.tolist(), table_z=float(table_z), resolution=int(resolution),
        workspace_size=float(workspace_size), workspace_centre=tuple(workspace_centre), workspace_yaw=float(workspace_yaw),
        reprojection_error_mm=err_mm, reprojection_error_px=err_px,
        method=f"ChArUco {squares[0]}x{squares[1]}, {square * 1000:.0f} mm squares, {found} corners",
    )
