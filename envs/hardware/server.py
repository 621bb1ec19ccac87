"""The robot-side fold server: serves :mod:`envs.hardware.protocol` over a driver and a camera.

    python -m envs.hardware.server --driver=sim --resolution=64              # simulated robot, loopback
    python -m envs.hardware.server --driver=franky --robot=172.16.0.2 \\
        --camera=realsense --calibration=calib.json --operator=console       # a real Franka
    python -m envs.hardware.server --help

One ZeroMQ ROUTER socket; motions (observe, fold, resets, home) run one at a time on a motion
thread while the serving thread keeps answering ``status`` and ``abort``. Before a fold moves the
arm, the server snaps the pick pixel to the nearest fabric pixel of the latest picture, maps it to
the base frame with the calibration, lets the driver plan the motion and checks every waypoint
against the safety box; a fold that fails the check is refused (status ``out_of_workspace`` with
the reason) and nothing moves. A resent request (same id) is answered from the record, never run
twice; a motion request naming an earlier session (sent before this process started) is refused.
The server binds 127.0.0.1 unless ``--bind`` says otherwise, and then requires a token
(``FOLDRL_SERVER_TOKEN`` or ``--token_file``).
"""

from __future__ import annotations

import argparse
import hmac
import ipaddress
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections import OrderedDict
from pathlib import Path

import numpy as np

from envs.appearance import FabricColour, snap_to_fabric
from envs.base import MAX_FOLD_DISTANCE
from envs.hardware import protocol as P
from envs.hardware.calibration import Calibration, CalibrationError
from envs.hardware.cameras import Camera, make_camera
from envs.hardware.drivers import Driver
from envs.hardware.safety import SafetyLimits

__all__ = ["FoldServer", "main", "SERVER_VERSION"]

SERVER_VERSION = "foldrl-server 1"
_REPLAYS_KEPT = 64


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class FoldServer:
    def __init__(
        self,
        driver: Driver,
        camera: Camera,
        calibration: Calibration,
        safety: SafetyLimits | None = None,
        *,
        bind: str = "127.0.0.1",
        port: int = 5555,
        token: str | None = None,
        fabric_colour: FabricColour | None = None,
        log=None,
    ) -> None:
        if not _is_loopback(bind) and not token:
            raise ValueError(
                f"binding {bind!r} exposes the robot beyond this machine: set a shared token "
                "(FOLDRL_SERVER_TOKEN or --token_file), or bind 127.0.0.1"
            )
        calibration.check(frame_shape=camera.frame_shape)
        self.driver, self.camera, self.calibration = driver, camera, calibration
        self.safety = safety or SafetyLimits.around(calibration)
        self.bind, self.port, self.token = bind, int(port), token or None
        self.colour = fabric_colour or FabricColour()
        self.session = P.new_id()
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._jobs: queue.Queue = queue.Queue()
        self._done: queue.Queue = queue.Queue()
        self._running: str | None = None  # id of the motion request in progress
        self._waiters: dict[str, list[bytes]] = {}
        self._replays: OrderedDict[str, dict] = OrderedDict()
        self._last_mask: np.ndarray | None = None
        self._last_error = ""
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._motion_loop, name="fold-server-motion", daemon=True)
        self.served = 0
        self.folds_run = 0  # folds handed to the driver (after every check)

    # ------------------------------------------------------------------ serving thread
    def serve(self) -> None:
        """Serve until :meth:`shutdown` (or SIGINT/SIGTERM when run as a program)."""
        import zmq

        ctx = zmq.Context()
        sock = ctx.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, P.HARD_REQUEST_BYTES)
        sock.bind(f"tcp://{self.bind}:{self.port}")
        self._worker.start()
        self.log(
            f"foldrl fold server: serving tcp://{self.bind}:{self.port} (protocol v{P.PROTOCOL_VERSION}, session "
            f"{self.session}, driver {self.driver.name}, camera {self.camera.name}, {self.calibration.resolution} px"
            f"{', token required' if self.token else ''})"
        )
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if poller.poll(10):
                    frames = sock.recv_multipart()
                    for reply in self._handle(frames):
                        sock.send_multipart(reply)
                while True:
                    try:
                        request_id, reply = self._done.get_nowait()
                    except queue.Empty:
                        break
                    for identity in self._waiters.pop(request_id, []):
                        sock.send_multipart([identity, b"", P.encode(reply)])
        finally:
            self._jobs.put(None)
            sock.close(0)
            ctx.term()
            self.driver.close()
            self.camera.close()

    def shutdown(self) -> None:
        self._stop.set()
        self.driver.stop()

    def _handle(self, frames: list[bytes]) -> list[list[bytes]]:
        """One incoming multipart message -> the replies to send now (``[identity, b"", payload]``)."""
        identity, payload = frames[0], frames[-1]
        if len(frames) != 3 or frames[1] != b"":
            return [[identity, b"", P.encode(P.reply_error(None, self.session, "malformed", "expected a ZeroMQ REQ envelope (one frame)"))]]

        def answer(message: dict) -> list[list[bytes]]:
            return [[identity, b"", P.encode(message)]]

        request_id = None
        try:
            message = P.decode(payload, P.MAX_REQUEST_BYTES)
            request_id = message.get("id") if isinstance(message.get("id"), str) else None
            request_id, call, args = P.validate_request(message)
            if self.token is not None:
                given = message.get("token")
                if not (isinstance(given, str) and hmac.compare_digest(given.encode(), self.token.encode())):
                    raise P.ProtocolError("auth", "missing or wrong token" if given else "this server requires a token")
        except P.ProtocolError as err:
            self.log(f"refused a request: {err.code}: {err}")
            return answer(P.reply_error(request_id, self.session, err.code, str(err)))
        except Exception as err:  # a message no check foresaw: refused, and the server keeps serving
            self.log(f"refused a request: malformed: {type(err).__name__}: {err}")
            return answer(P.reply_error(request_id, self.session, "malformed", f"unreadable request ({type(err).__name__})"))
        self.served += 1
        if call == "status":
            return answer(P.reply_ok(request_id, self.session, self._status()))
        if call == "abort":
            running = self._running is not None
            self.driver.stop()
            self.log("abort requested" + (" during a motion" if running else " (no motion running)"))
            return answer(P.reply_ok(request_id, self.session, {"aborted": running}))
        expected = message.get("session")
        if call in P.MOTION_CALLS and expected is not None and expected != self.session:
            self.log(f"refused {call}: stale_session {expected} (this server's is {self.session})")
            return answer(P.reply_error(
                request_id, self.session, "stale_session",
                f"{call} names session {expected}; this server's is {self.session} (it restarted): observe again",
            ))
        if request_id in self._replays:  # a resend of a finished request: its recorded reply
            return answer(self._replays[request_id])
        if request_id == self._running:  # a resend while it runs: answer this identity too when done
            self._waiters[request_id].append(identity)
            return []
        if self._running is not None:
            return answer(P.reply_error(request_id, self.session, "busy", f"a motion ({self._running}) is running; one at a time"))
        self._running = request_id
        self._waiters[request_id] = [identity]
        self.driver.begin_motion()
        self._jobs.put((request_id, call, args))
        return []

    def _status(self) -> dict:
        c = self.calibration
        return {
            "server": SERVER_VERSION,
            "protocol": P.PROTOCOL_VERSION,
            "driver": self.driver.name,
            "camera": self.camera.name,
            "resolution": c.resolution,
            "workspace_size": c.workspace_size,
            "calibration": {"method": c.method, "created": c.created, "frame_shape": list(c.frame_shape),
                            "reprojection_error_mm": c.reprojection_error_mm},
            "busy": self._running is not None,
            "folds_run": self.folds_run,
            "last_error": self._last_error,
            "limits": self.safety.to_dict(),
            "health": self.driver.health(),
        }

    # ------------------------------------------------------------------ motion thread
    def _motion_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            request_id, call, args = job
            try:
                reply = P.reply_ok(request_id, self.session, getattr(self, f"_do_{call}")(**args))
            except Exception as err:  # a driver or camera failure: report it, keep serving
                self._last_error = f"{call}: {type(err).__name__}: {err}"
                self.log(f"{call} failed:\n{traceback.format_exc()}")
                reply = P.reply_error(request_id, self.session, "driver", self._last_error)
            self._replays[request_id] = reply
            while len(self._replays) > _REPLAYS_KEPT:
                self._replays.popitem(last=False)
            self._running = None
            self._done.put((request_id, reply))

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        frame = self.camera.capture()
        image = self.calibration.rectify(frame)
        mask = self.colour.mask(image)
        self._last_mask = mask
        return image, mask

    def _do_observe(self) -> dict:
        outcome = self.driver.home()
        if outcome[0] != "ok":
            raise RuntimeError(f"could not reach the observation pose: {outcome[0]}: {outcome[1]}")
        image, mask = self._observe()
        return {"pixels": P.pack_image(image), "fabric_mask": P.pack_mask(mask), "timestamp": time.time()}

    def _snap(self, row: float, col: float) -> tuple[float, float] | None:
        mask = self._last_mask if self._last_mask is not None else self._observe()[1]
        snapped = snap_to_fabric(mask, row, col)
        return None if snapped is None else snapped[:2]

    def _motion_result(self, outcome, t0: float, **extra) -> dict:
        status, reason = outcome
        if status not in P.FOLD_STATUSES:
            raise RuntimeError(f"driver {self.driver.name} returned unknown status {status!r}")
        self._last_mask = None  # the towel may have moved
        return {"status": status, "reason": reason, "seconds": time.time() - t0, **extra}

    def _do_fold(self, row: float, col: float, angle: float, distance: float) -> dict:
        t0 = time.time()
        res = self.calibration.resolution
        if not self.calibration.camera.contains_pixel(row, col):
            return {"status": "out_of_workspace", "reason": f"pick pixel ({row:.1f}, {col:.1f}) lies outside the {res}x{res} image",
                    "seconds": 0.0, "pick_pixel": [row, col]}
        if not (0.0 <= distance <= MAX_FOLD_DISTANCE):
            return {"status": "out_of_workspace", "reason": f"fold distance {distance!r} m is outside [0, {MAX_FOLD_DISTANCE}]",
                    "seconds": 0.0, "pick_pixel": [row, col]}
        snapped = self._snap(row, col)
        if snapped is None:
            return {"status": "no_op", "reason": "no fabric in view", "seconds": time.time() - t0, "pick_pixel": [row, col]}
        pick = self.calibration.pixel_to_base(*snapped)
        plan = self.driver.plan_fold(pick, self.calibration.direction_to_base(angle), distance)
        refusal = self.safety.check(plan.waypoints, distance)
        if refusal:
            self.log(f"refused fold at pixel {snapped}: {refusal}")
            return {"status": "out_of_workspace", "reason": refusal, "seconds": time.time() - t0, "pick_pixel": list(snapped)}
        self.folds_run += 1
        return self._motion_result(self.driver.fold(plan), t0, pick_pixel=list(snapped))

    def _do_soft_reset(self) -> dict:
        t0 = time.time()
        mask = self._observe()[1]
        centre = None
        if mask.any():
            rows, cols = np.nonzero(mask)
            centre = self.calibration.pixel_to_base(float(rows.mean()), float(cols.mean()))
            refusal = self.safety.check(self.driver.soft_reset_waypoints(centre))
            if refusal:
                return {"status": "out_of_workspace", "reason": refusal, "seconds": time.time() - t0}
        return self._motion_result(self.driver.soft_reset(centre), t0)

    def _do_flat_reset(self, jittered: bool) -> dict:
        return self._motion_result(self.driver.flat_reset(jittered), time.time())

    def _do_home(self) -> dict:
        return self._motion_result(self.driver.home(), time.time())


# ---------------------------------------------------------------------- program
def _token(args) -> str | None:
    if args.token_file:
        token = Path(args.token_file).read_text().strip()
        if not token:
            raise ValueError(f"token file {args.token_file} is empty")
        return token
    return os.environ.get("FOLDRL_SERVER_TOKEN") or None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.server", description=__doc__.split("\n\n")[0])
    ap.add_argument("--driver", choices=("sim", "franky"), default="sim")
    ap.add_argument("--bind", default="127.0.0.1", help="address to listen on (not loopback: a token is required)")
    ap.add_argument("--port", type=int, default=5555)
    ap.add_argument("--token_file", default="", help="file holding the shared token (else FOLDRL_SERVER_TOKEN)")
    ap.add_argument("--calibration", default="", help="calibration JSON (python -m envs.hardware.calibrate); sim: exact if omitted")
    ap.add_argument("--safety", default="", help="safety box JSON (x, y, z [min, max] in the base frame); default: around the calibration")
    ap.add_argument("--resolution", type=int, default=200, help="observation size in pixels (must match the calibration)")
    ap.add_argument("--workspace_size", type=float, default=0.33)
    ap.add_argument("--camera", default="", help="sim | opencv:<index>[:WxH] | realsense[:WxH] | image:<file> (default: sim for --driver=sim)")
    ap.add_argument("--sim_backend", default="sapien", help="sim driver: the envs backend behind the server (sapien, ideal)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robot", default="", help="franky driver: the robot's FCI address")
    ap.add_argument("--realtime_ignore", action="store_true", help="franky driver: run without a real-time kernel (franky-sim)")
    ap.add_argument("--dynamics", type=float, default=0.15, help="franky driver: relative dynamics factor (0, 1]")
    ap.add_argument("--contact_force", type=float, default=5.0, help="franky driver: N that end the descent onto the cloth")
    ap.add_argument("--operator", choices=("none", "console"), default="none", help="who lays the towel flat for a flat reset")
    args = ap.parse_args(argv)
    try:
        server = _build(args)
    except (ValueError, CalibrationError, OSError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # a robot or camera that cannot be opened (franky's and the cameras' own errors)
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: server.shutdown())
    signal.signal(signal.SIGINT, lambda *_: server.shutdown())
    server.serve()
    return 0


def _build(args) -> FoldServer:
    token = _token(args)
    if args.driver == "sim":
        from envs.hardware.drivers import SimDriver

        driver = SimDriver(args.sim_backend, seed=args.seed, resolution=args.resolution, workspace_size=args.workspace_size)
        camera = make_camera(args.camera or "sim", driver)
        calibration = Calibration.load(args.calibration) if args.calibration else camera.calibration
    else:
        if not args.robot:
            raise ValueError("--driver=franky needs --robot=<FCI address>")
        if not args.calibration:
            raise ValueError("--driver=franky needs --calibration=<file> (python -m envs.hardware.calibrate)")
        if not args.camera:
            raise ValueError("--driver=franky needs --camera=opencv:<index>, realsense or image:<file>")
        calibration = Calibration.load(args.calibration)
        from envs.hardware.drivers import FrankyDriver, console_operator

        driver = FrankyDriver(
            args.robot, table_z=calibration.table_z, dynamics=args.dynamics, contact_force=args.contact_force,
            realtime_ignore=args.realtime_ignore, operator=console_operator if args.operator == "console" else None,
        )
        camera = make_camera(args.camera)
    calibration.check(resolution=args.resolution)
    safety = SafetyLimits.load(args.safety) if args.safety else None
    return FoldServer(driver, camera, calibration, safety, bind=args.bind, port=args.port, token=token)


if __name__ == "__main__":
    raise SystemExit(main())
