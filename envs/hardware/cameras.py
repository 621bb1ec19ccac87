"""Cameras of the fold server: raw RGB frames at the observation pose (rectified by the calibration).

* :class:`SimCamera` -- the simulated robot's wrist camera (:class:`~envs.hardware.drivers.SimDriver`).
* :class:`OpenCVCamera` -- any ``cv2.VideoCapture`` source (a device index or a stream address).
* :class:`RealSenseCamera` -- an Intel RealSense colour stream through ``pyrealsense2`` (installed
  separately: ``pip install pyrealsense2``).
* :class:`ImageFileCamera` -- a picture file, read at every capture: for dry runs of a driver's
  motions with no camera (the picture never changes with the folds).

``frame_shape`` is fixed when the camera opens; the server refuses a calibration made for another.
"""

from __future__ import annotations

import abc

import numpy as np

__all__ = ["Camera", "CameraError", "SimCamera", "OpenCVCamera", "RealSenseCamera", "ImageFileCamera", "make_camera"]


class CameraError(RuntimeError):
    pass


class Camera(abc.ABC):
    name = "abstract"
    frame_shape: tuple[int, int]

    @abc.abstractmethod
    def capture(self) -> np.ndarray:
        """One RGB uint8 frame ``[H, W, 3]``; :class:`CameraError` when none comes."""

    def close(self) -> None:
        pass


class SimCamera(Camera):
    name = "sim"

    def __init__(self, driver) -> None:
        self.driver = driver
        self.frame_shape = tuple(driver.env.camera.shape)

    @property
    def calibration(self):
        from envs.hardware.calibration import Calibration

        return Calibration.exact(self.driver.env.camera)

    def capture(self) -> np.ndarray:
        return self.driver.image()


class OpenCVCamera(Camera):
    name = "opencv"

    def __init__(self, source: int | str = 0, width: int = 0, height: int = 0, warmup_frames: int = 5) -> None:
        import cv2

        self.cv2 = cv2
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            raise CameraError(f"OpenCV could not open camera {source!r}")
        if width and height:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        for _ in range(warmup_frames):  # auto exposure settles over the first frames
            self.cap.read()
        frame = self._read()
        self.frame_shape = frame.shape[:2]
        self.source = source

    def _read(self) -> np.ndarray:
        ok, frame = self.cap.read()
        if not ok or frame is None:
            raise CameraError("the OpenCV camera returned no frame")
        return self.cv2.cvtColor(frame, self.cv2.COLOR_BGR2RGB)

    def capture(self) -> np.ndarray:
        self.cap.grab()  # drop the buffered frame: the picture must be taken now, at the observation pose
        frame = self._read()
        if frame.shape[:2] != self.frame_shape:
            raise CameraError(f"the camera changed its frame size from {self.frame_shape} to {frame.shape[:2]}")
        return frame

    def close(self) -> None:
        self.cap.release()


class RealSenseCamera(Camera):
    name = "realsense"

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise CameraError("the RealSense camera needs pyrealsense2: pip install pyrealsense2") from None
        self.rs = rs
        self.pipeline = rs.pipeline()
        config = rs.config()
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipeline.start(config)
        for _ in range(15):
            self.pipeline.wait_for_frames()
        self.frame_shape = (height, width)

    def capture(self) -> np.ndarray:
        frames = self.pipeline.wait_for_frames(5000)
        colour = frames.get_color_frame()
        if not colour:
            raise CameraError("the RealSense camera returned no colour frame")
        return np.asanyarray(colour.get_data()).copy()

    def close(self) -> None:
        self.pipeline.stop()


class ImageFileCamera(Camera):
    name = "image"

    def __init__(self, path: str) -> None:
        self.path = path
        self.frame_shape = self.capture().shape[:2]

    def capture(self) -> np.ndarray:
        import cv2

        bgr = cv2.imread(self.path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise CameraError(f"cannot read the picture {self.path!r}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def make_camera(spec: str, driver=None) -> Camera:
    """``sim`` | ``opencv:<index or address>[:<width>x<height>]`` | ``realsense[:<width>x<height>]`` |
    ``image:<file>``."""
    kind, _, rest = spec.partition(":")
    if kind == "sim":
        if driver is None or not hasattr(driver, "image"):
            raise ValueError("camera 'sim' needs the sim driver")
        return SimCamera(driver)
    if kind == "opencv":
        source, _, size = rest.partition(":") if not rest.startswith(("rtsp", "http")) else (rest, "", "")
        w, _, h = size.partition("x")
        return OpenCVCamera(int(source) if source.isdigit() else (source or 0), int(w or 0), int(h or 0))
    if kind == "realsense":
        w, _, h = rest.partition("x")
        return RealSenseCamera(int(w or 640), int(h or 480))
    if kind == "image":
        return ImageFileCamera(rest)
    raise ValueError(f"unknown camera {spec!r}; use sim, opencv:<index>[:WxH], realsense[:WxH] or image:<file>")
