"""The learning machine's side of the hardware path: a protocol client and the fold env on top of it.

:class:`FoldServerClient` sends one request at a time over a ZeroMQ REQ socket. Every call has a
timeout. While a motion runs it pings the server (``status`` on a second socket) every
``heartbeat_s``; when the server stops answering it reconnects with exponential backoff and resends
the request under the same id -- the server answers a resent motion from its record, so a fold never
runs twice. When no answer comes for ``reconnect_s`` it raises :class:`FoldServerUnavailable`. When
the server's session changes (the server process restarted) it raises :class:`FoldServerRestarted`:
the towel and the robot may have been moved, so the env must not go on from its last observation.
A motion request names the session it was planned in, so a restarted server refuses it without
moving, also when it is resent after the restart.

:class:`HardwareFoldEnv` (backend ``"hardware"``) is the fold-env interface over that client; the
recipes run on it unchanged. A refused or failed fold comes back as a flagged transition (its
``fold_status``); a failed call raises: never a silently wrong observation. Its camera resolution and
workspace must equal the server's calibration, or it refuses to start.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from envs.base import FoldEnv, FoldStatus, ResetMode
from envs.hardware import protocol as P

__all__ = [
    "FoldServerClient",
    "FoldServerError",
    "FoldServerUnavailable",
    "FoldServerRestarted",
    "HardwareFoldEnv",
]


class FoldServerError(ConnectionError):
    """The server refused a request; ``code`` is the protocol's error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"fold server refused the request ({code}): {message}")
        self.code = code


class FoldServerUnavailable(ConnectionError):
    """No answer from the server within the reconnect window."""


class FoldServerRestarted(ConnectionError):
    """The server process restarted since this client first connected."""


class FoldServerClient:
    def __init__(
        self,
        address: str = "tcp://127.0.0.1:5555",
        *,
        token: str | None = None,
        timeout_s: float = 10.0,
        motion_timeout_s: float = 600.0,
        reconnect_s: float = 30.0,
        heartbeat_s: float = 2.0,
    ) -> None:
        import zmq

        for name, v in (("timeout_s", timeout_s), ("motion_timeout_s", motion_timeout_s), ("reconnect_s", reconnect_s), ("heartbeat_s", heartbeat_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if not address.startswith(("tcp://", "ipc://")):
            raise ValueError(f"fold server address must look like tcp://host:port, got {address!r}")
        self.zmq = zmq
        self.address = address
        self.token = token
        self.timeout_s, self.motion_timeout_s = float(timeout_s), float(motion_timeout_s)
        self.reconnect_s, self.heartbeat_s = float(reconnect_s), float(heartbeat_s)
        self.session: str | None = None
        self.reconnects = 0
        self._ctx = zmq.Context.instance()  # shared, never terminated: closing a client closes its sockets
        self._sock = None

    # ------------------------------------------------------------------ sockets
    def _socket(self):
        s = self._ctx.socket(self.zmq.REQ)
        s.setsockopt(self.zmq.LINGER, 0)
        s.setsockopt(self.zmq.MAXMSGSIZE, P.MAX_REPLY_BYTES)
        s.connect(self.address)
        return s

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None

    def close(self) -> None:
        self._drop()

    def _exchange(self, sock, message: dict, wait_s: float) -> dict | None:
        """Send on a fresh-or-idle REQ socket and wait up to ``wait_s``; None on silence."""
        sock.send(P.encode(message))
        if not sock.poll(int(wait_s * 1000)):
            return None
        return self._check(P.decode(sock.recv(), P.MAX_REPLY_BYTES), message)

    def _check(self, reply: dict, message: dict) -> dict:
        if reply.get("id") not in (message["id"], None):
            raise P.ProtocolError("malformed", f"reply for request {reply.get('id')!r}, expected {message['id']!r}")
        session = reply.get("session")
        if self.session is None:
            self.session = session
        elif session != self.session:
            raise FoldServerRestarted(
                f"the fold server at {self.address} restarted (session {self.session} -> {session}); the robot and "
                "towel may have moved since the last observation. Completed transitions are kept; start a new "
                "episode (rerun the collection to resume)"
            )
        return reply

    def _alive(self) -> bool:
        """A ``status`` ping on its own socket (also notices a restarted server)."""
        sock = self._socket()
        try:
            return self._exchange(sock, P.request("status", token=self.token), self.heartbeat_s) is not None
        finally:
            sock.close(0)

    # ------------------------------------------------------------------ calls
    def call(self, call: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """One request -> its ``result``; raises :class:`FoldServerError` for a refusal."""
        try:
            return self._call(call, args)
        except (ConnectionError, P.ProtocolError):
            self._drop()  # a REQ socket left waiting for a reply cannot send again
            raise

    def _call(self, call: str, args: dict[str, Any] | None) -> dict[str, Any]:
        motion = call in P.MOTION_CALLS
        # a motion names the session it was planned in: a restarted server refuses it unmoved
        message = P.request(call, args, token=self.token, session=self.session if motion else None)
        budget = self.motion_timeout_s if motion else self.timeout_s
        started = time.monotonic()
        silent_since: float | None = None
        backoff = 0.25
        while True:
            if self._sock is None:
                self._sock = self._socket()
            self._sock.send(P.encode(message))
            reply = None
            lost = False
            while reply is None and not lost:
                waited = time.monotonic() - started
                if waited > budget:
                    self._drop()
                    if motion:
                        self.abort_quietly()
                    raise FoldServerUnavailable(
                        f"{call} got no reply from {self.address} within {budget:.0f} s" + (" (abort sent)" if motion else "")
                    )
                if self._sock.poll(int(min(self.heartbeat_s, budget) * 1000)):
                    reply = self._check(P.decode(self._sock.recv(), P.MAX_REPLY_BYTES), message)
                elif not motion or not self._alive():
                    lost = True
                else:
                    silent_since = None  # the server answers pings: the motion is still running
            if reply is not None:
                break
            # the server went silent: reconnect with backoff and resend under the same id
            self._drop()
            silent_since = silent_since or time.monotonic()
            if time.monotonic() - silent_since > self.reconnect_s:
                raise FoldServerUnavailable(
                    f"no answer from the fold server at {self.address} for {self.reconnect_s:.0f} s ({call}): is it "
                    "running? Completed transitions are kept; rerun to resume"
                )
            time.sleep(backoff)
            backoff = min(backoff * 2, 4.0)
            self.reconnects += 1
            started = time.monotonic()
        if not reply.get("ok"):
            error = reply.get("error") or {}
            raise FoldServerError(str(error.get("code")), str(error.get("message")))
        result = reply.get("result")
        if not isinstance(result, dict):
            raise P.ProtocolError("malformed", f"reply to {call} has no result map")
        return result

    def abort_quietly(self) -> bool:
        """Send ``abort`` on its own socket; True when the server confirmed."""
        sock = self._socket()
        try:
            return self._exchange(sock, P.request("abort", token=self.token), self.heartbeat_s) is not None
        except Exception:
            return False
        finally:
            sock.close(0)


def _status(name: Any) -> FoldStatus:
    try:
        return FoldStatus[str(name).upper()]
    except KeyError:
        raise P.ProtocolError("malformed", f"unknown fold status {name!r} from the server") from None


class HardwareFoldEnv(FoldEnv):
    """The fold env of a robot behind a fold server (``python -m envs.hardware.server``).

    Extra arguments: ``server`` (``tcp://host:port``), ``token`` (default: ``FOLDRL_SERVER_TOKEN``),
    ``timeout_s``, ``motion_timeout_s``, ``reconnect_s``, ``heartbeat_s`` (see
    :class:`FoldServerClient`). The flat-reset randomisation is the server's; ``flat_jitter_*`` are
    ignored. ``get_state``/``set_state`` are not available: a real towel cannot be restored."""

    backend_name = "hardware"
    saves_state = False

    def __init__(
        self,
        *,
        server: str = "tcp://127.0.0.1:5555",
        token: str | None = None,
        timeout_s: float = 10.0,
        motion_timeout_s: float = 600.0,
        reconnect_s: float = 30.0,
        heartbeat_s: float = 2.0,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.client = FoldServerClient(
            server, token=token if token is not None else os.environ.get("FOLDRL_SERVER_TOKEN"),
            timeout_s=timeout_s, motion_timeout_s=motion_timeout_s, reconnect_s=reconnect_s, heartbeat_s=heartbeat_s,
        )
        self.server_status = self.client.call("status")
        res, size = self.server_status.get("resolution"), self.server_status.get("workspace_size")
        if res != self.camera.resolution:
            raise ValueError(
                f"the fold server at {server} is calibrated for {res}x{res} images, this env is configured for "
                f"{self.camera.resolution}x{self.camera.resolution}: set the env's resolution to {res} or recalibrate"
            )
        if not (isinstance(size, float) and abs(size - self.camera.workspace_size) < 1e-9):
            raise ValueError(
                f"the fold server's calibrated workspace is {size!r} m, this env's is {self.camera.workspace_size} m"
            )
        self._mask: np.ndarray | None = None
        self.last_fold: dict[str, Any] = {}

    def _motion(self, call: str, **args) -> dict[str, Any]:
        return self.client.call(call, args)

    def _fabric_reset(self, mode: ResetMode) -> None:
        if mode is ResetMode.SOFT:
            result = self._motion("soft_reset")
        else:
            result = self._motion("flat_reset", jittered=mode is ResetMode.FLAT_JITTERED)
        if result.get("status") != "ok":
            raise RuntimeError(f"{mode.name.lower()} reset failed on the robot: {result.get('status')}: {result.get('reason')}")

    def _fabric_fold(self, pick_xy, angle: float, distance: float) -> FoldStatus:
        row, col = self.camera.world_to_pixel(*pick_xy)
        self.last_fold = self._motion("fold", row=float(row), col=float(col), angle=float(angle), distance=float(distance))
        return _status(self.last_fold.get("status"))

    def _render(self) -> np.ndarray:
        result = self._motion("observe")
        shape = self.camera.shape
        pixels = P.unpack_image(result.get("pixels"), (*shape, 3))
        self._mask = P.unpack_mask(result.get("fabric_mask"), shape)
        return pixels

    def _fabric_mask(self, pixels: np.ndarray) -> np.ndarray:
        return self._mask if self._mask is not None else super()._fabric_mask(pixels)

    def _fabric_state(self) -> dict[str, Any]:
        raise NotImplementedError("the hardware env cannot save its state: a real towel cannot be restored")

    def _fabric_set_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError("the hardware env cannot restore a state: a real towel cannot be restored")

    def abort(self) -> bool:
        """Stop the robot's running motion now (from any thread); True when the server confirmed."""
        return self.client.abort_quietly()

    def close(self, *, raise_if_closed: bool = True) -> None:
        if not self.is_closed:
            self.client.close()
        super().close(raise_if_closed=raise_if_closed)
