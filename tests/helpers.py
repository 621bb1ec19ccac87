"""Helpers shared by the tests (constants, geometry, fold-server processes); fixtures live in conftest.py."""

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RES = 64  # tests run the analytic env at 64 px; the paper's 200 px is the recipes' default


def rigid_pose(before: np.ndarray, after: np.ndarray) -> tuple[float, np.ndarray]:
    """The turn (radians) and centre shift that carry the points ``before`` (xy) onto ``after`` (2-D Kabsch)."""
    a, b = before - before.mean(axis=0), after - after.mean(axis=0)
    h = a.T @ b
    return math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]), after.mean(axis=0) - before.mean(axis=0)


def value(img: np.ndarray) -> np.ndarray:
    return img.max(axis=-1).astype(np.float32) / 255.0



ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``python -m envs.hardware.server`` as a real process; ``start`` waits for its 'serving' line."""

    def __init__(self, args: list[str], log: Path, env: dict | None = None) -> None:
        self.args, self.log, self.env = args, log, env
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 240.0) -> "ServerProcess":
        self.log.parent.mkdir(parents=True, exist_ok=True)
        out = open(self.log, "a")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "envs.hardware.server", *self.args], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
            env={**os.environ, **(self.env or {})},
        )
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            if "foldrl fold server: serving" in self.log.read_text():
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"fold server exited with {self.proc.returncode}:\n{self.log.read_text()}")
            time.sleep(0.1)
        raise TimeoutError(f"fold server did not start within {timeout} s:\n{self.log.read_text()}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


def _refuse_to_start():
    raise RuntimeError("this object cannot be unpickled in a worker")


class UnstartableFactory:
    """Pickles in the parent, but unpickling it (in a spawned worker's start) raises: a worker that
    cannot start, as when the code it imports changed under a running job."""

    def __reduce__(self):
        return (_refuse_to_start, ())
