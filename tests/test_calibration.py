"""Camera calibration: a ChArUco board seen by a tilted camera with a known (ground-truth) table
homography; the calibration command must recover the pixel <-> base-frame map to ~1 mm."""

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
from helpers import ROOT

from envs.camera import CameraModel
from envs.hardware.calibration import Calibration, CalibrationError, charuco_board
from envs.hardware.safety import SafetyLimits

SQUARES, SQUARE, MARKER = (7, 5), 0.04, 0.03
ORIGIN, YAW = (0.53, 0.12), math.radians(-85.0)  # board corner 0 and its first row in the base frame
PX_PER_M = 3000.0
# ground truth: base (x, y, 1) -> raw camera pixel (u, v, 1) of a camera looking down, tilted a little
RAW_FROM_BASE = np.array([[0.0, -1500.0, 320.0], [-1500.0, 0.0, 915.0], [0.05, 0.08, 1.0]])


def _board_to_base() -> np.ndarray:
    """board image pixel (u, v, 1) -> base (x, y, 1) under the module's board pose."""
    c, s = math.cos(YAW), math.sin(YAW)
    ex, ey = np.array([c, s]), np.array([s, -c])
    corner0 = np.array([SQUARE, SQUARE])  # board metres of the first inner corner
    m = np.eye(3)
    m[:2, 0] = ex / PX_PER_M
    m[:2, 1] = ey / PX_PER_M
    m[:2, 2] = np.asarray(ORIGIN) - corner0[0] * ex - corner0[1] * ey
    return m


def raw_frame(shape=(480, 640)) -> np.ndarray:
    board = charuco_board(SQUARES, SQUARE, MARKER)
    size = (int(SQUARES[0] * SQUARE * PX_PER_M), int(SQUARES[1] * SQUARE * PX_PER_M))
    img = board.generateImage(size, marginSize=0)
    m = RAW_FROM_BASE @ _board_to_base()
    frame = cv2.warpPerspective(img, m, (shape[1], shape[0]), flags=cv2.INTER_AREA, borderValue=140)
    rng = np.random.default_rng(0)
    frame = np.clip(frame.astype(np.float32) + rng.normal(0, 3, frame.shape), 0, 255).astype(np.uint8)
    return np.repeat(frame[..., None], 3, axis=2)


def _truth_base(u, v) -> np.ndarray:
    p = np.linalg.inv(RAW_FROM_BASE) @ np.array([u, v, 1.0])
    return p[:2] / p[2]


def test_charuco_calibration_recovers_the_table_homography(tmp_path):
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), cv2.cvtColor(raw_frame(), cv2.COLOR_RGB2BGR))
    out = tmp_path / "calibration.json"
    run = subprocess.run(
        [sys.executable, "-m", "envs.hardware.calibrate", f"--image={image}", f"--board_origin={ORIGIN[0]},{ORIGIN[1]}",
         f"--board_yaw_deg={math.degrees(YAW)}", "--table_z=0.02", "--workspace_centre=0.45,0.0", "--resolution=64",
         f"--out={out}", f"--preview={tmp_path / 'preview.png'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "reprojection error" in run.stdout
    cal = Calibration.load(out)
    assert cal.frame_shape == (480, 640) and cal.resolution == 64 and cal.table_z == 0.02
    assert cal.reprojection_error_mm < 1.0, cal.reprojection_error_mm
    h = np.asarray(cal.homography)
    for u, v in [(100, 80), (320, 240), (560, 400), (200, 420)]:
        p = h @ np.array([u, v, 1.0])
        assert np.linalg.norm(p[:2] / p[2] - _truth_base(u, v)) < 0.0015  # metres
    # rectified pixels land where the workspace says: the image centre is the workspace centre
    centre = cal.pixel_to_base(31.5, 31.5)
    assert centre[:2] == pytest.approx([0.45, 0.0], abs=1e-9) and centre[2] == 0.02
    # and the rectified picture shows the board where it lies in the base frame: its corner 0
    rect = cal.rectify(raw_frame())
    assert rect.shape == (64, 64, 3) and (tmp_path / "preview.png").exists()
    cam = CameraModel(resolution=64)
    wx, wy = ORIGIN[0] - 0.45, ORIGIN[1] - 0.0
    r, c = cam.world_to_pixel(wx, wy)
    assert 0 <= r < 64 and 0 <= c < 64
    # a board corner is where four squares meet: two dark and two light diagonally around it
    patch = rect[int(round(r)) - 3 : int(round(r)) + 4, int(round(c)) - 3 : int(round(c)) + 4, 0].astype(float)
    assert patch.max() - patch.min() > 100


def test_calibration_refusals(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    run = subprocess.run(
        [sys.executable, "-m", "envs.hardware.calibrate", f"--image={blank}", "--board_origin=0.4,0.1",
         "--workspace_centre=0.45,0", f"--out={tmp_path / 'c.json'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2 and "found 0 ChArUco corners" in run.stderr, run.stderr
    assert not (tmp_path / "c.json").exists()
    cal = Calibration.exact(CameraModel(resolution=64))
    with pytest.raises(CalibrationError, match="480x640 frames but the calibration was made for 64x64"):
        cal.rectify(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(CalibrationError, match="200x200 differs from the calibration's 64x64"):
        cal.check(resolution=200)
    frame = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert (cal.rectify(frame) == frame).all()  # the simulated camera's exact calibration is the identity
    (tmp_path / "other.json").write_text('{"format": "something-else"}')
    with pytest.raises(CalibrationError, match="not a foldrl calibration"):
        Calibration.load(tmp_path / "other.json")
    limits = SafetyLimits.around(cal)
    assert limits.check(np.array([[0.0, 0.0, 0.05]])) is None
    assert "z=-0.020" in limits.check(np.array([[0.0, 0.0, -0.02]]))


def test_the_opencv_camera_reads_rgb_frames_of_a_fixed_size(tmp_path):
    """OpenCVCamera on a real VideoCapture source (a video file stands in for the device)."""
    from envs.hardware.cameras import CameraError, make_camera

    video = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (80, 60))
    for _ in range(12):
        writer.write(np.dstack([np.zeros((60, 80), np.uint8), np.zeros((60, 80), np.uint8), np.full((60, 80), 220, np.uint8)]))  # BGR red
    writer.release()
    cam = make_camera(f"opencv:{video}")
    assert cam.frame_shape == (60, 80)
    frame = cam.capture()
    assert frame.shape == (60, 80, 3) and frame[..., 0].mean() > 180 and frame[..., 2].mean() < 40  # RGB order
    cam.close()
    with pytest.raises(CameraError, match="could not open"):
        make_camera(f"opencv:{tmp_path / 'missing.avi'}")
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        with pytest.raises(CameraError, match="pip install pyrealsense2"):
            make_camera("realsense")
