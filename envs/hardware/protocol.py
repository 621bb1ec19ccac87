"""The fold-server wire protocol: ZeroMQ (REQ client, ROUTER server) carrying msgpack maps.

Version 1. Every message is one ZeroMQ frame holding one msgpack map; nothing else is ever
deserialised (no pickle, no msgpack extension types). A request::

    {"protocol": "foldrl-fold", "v": 1, "id": "<hex>", "call": "<name>", "args": {...}, "token": "<str>"}

``token`` is present only when the server requires one. ``id`` names the request; the client reuses
it when it resends after a timeout, and the server then answers from its record instead of moving
the robot twice. A motion request may also carry ``"session": "<hex>"``, the server session its
client last saw: a server of another session (a restarted one) refuses it with ``stale_session`` and
moves nothing, so a fold planned on a picture from before the restart never runs. A reply::

    {"v": 1, "id": "<hex>", "session": "<hex>", "ok": true, "result": {...}}
    {"v": 1, "id": "<hex>", "session": "<hex>", "ok": false, "error": {"code": "<code>", "message": "<text>"}}

``session`` is new every time the server process starts; a client that sees it change knows the
robot side restarted and that its last observation may be stale.

Calls and their ``args`` -> ``result``:

===============  ====================================  =============================================
call             args                                  result
===============  ====================================  =============================================
``status``       {}                                    server, driver, camera, resolution, calibration,
                                                       busy, last_error, limits
``observe``      {}                                    ``pixels``, ``fabric_mask`` (images, below),
                                                       ``timestamp`` (server clock, s)
``fold``         ``row``, ``col``, ``angle``,          ``status`` (a fold status name), ``reason``,
                 ``distance`` (floats, the             ``pick_pixel`` (after snapping to the fabric),
                 conventions of :mod:`envs.camera`)    ``seconds``
``soft_reset``   {}                                    ``status``, ``reason``, ``seconds``
``flat_reset``   ``jittered`` (bool)                   ``status``, ``reason``, ``seconds``
``home``         {}                                    ``status``, ``reason``, ``seconds``
``abort``        {}                                    ``aborted`` (bool: a motion was running)
===============  ====================================  =============================================

An image is ``{"shape": [h, w, c], "dtype": "uint8", "data": <bytes>}`` (row-major); a mask is
``{"shape": [h, w], "dtype": "bits", "data": <np.packbits bytes>}``.

Error codes: ``malformed`` (not a msgpack map of the right shape), ``too_large`` (over
:data:`MAX_REQUEST_BYTES`), ``version`` (another protocol version), ``auth`` (missing or wrong
token), ``unknown_call``, ``bad_args`` (wrong or non-finite argument), ``busy`` (a motion is running),
``stale_session`` (a motion request naming another session than the server's),
``driver`` (the driver failed outside a fold; the message says how). A fold the safety check or the
driver refuses is not an error: it is a result with a failure ``status`` and its ``reason``.
"""

from __future__ import annotations

import math
import uuid
from typing import Any

import msgpack
import numpy as np

from envs.base import FoldStatus

__all__ = [
    "PROTOCOL",
    "PROTOCOL_VERSION",
    "MAX_REQUEST_BYTES",
    "MAX_REPLY_BYTES",
    "CALLS",
    "MOTION_CALLS",
    "FOLD_STATUSES",
    "ProtocolError",
    "encode",
    "decode",
    "request",
    "reply_ok",
    "reply_error",
    "validate_request",
    "pack_image",
    "unpack_image",
    "pack_mask",
    "unpack_mask",
    "new_id",
]

PROTOCOL = "foldrl-fold"
PROTOCOL_VERSION = 1
MAX_REQUEST_BYTES = 64 * 1024  # requests are small maps; anything bigger is refused with `too_large`
MAX_REPLY_BYTES = 64 * 1024 * 1024  # replies carry images; the client drops bigger ones
HARD_REQUEST_BYTES = 1024 * 1024  # ZeroMQ drops the connection of a peer sending more (ZMQ_MAXMSGSIZE)

# call -> {arg name: type}; every listed arg is required, no other is accepted
CALLS: dict[str, dict[str, type]] = {
    "status": {},
    "observe": {},
    "fold": {"row": float, "col": float, "angle": float, "distance": float},
    "soft_reset": {},
    "flat_reset": {"jittered": bool},
    "home": {},
    "abort": {},
}
MOTION_CALLS = frozenset({"observe", "fold", "soft_reset", "flat_reset", "home"})  # run one at a time
# the names of envs.base.FoldStatus, lower case, as they travel on the wire
FOLD_STATUSES = tuple(s.name.lower() for s in FoldStatus)


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``code`` is the wire error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def new_id() -> str:
    return uuid.uuid4().hex


def encode(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def decode(frame: bytes, limit: int) -> dict[str, Any]:
    """One frame -> a msgpack map, or :class:`ProtocolError` (``too_large`` / ``malformed``)."""
    if len(frame) > limit:
        raise ProtocolError("too_large", f"message of {len(frame)} bytes exceeds the {limit}-byte limit")
    try:
        message = msgpack.unpackb(frame, raw=False, strict_map_key=True, ext_hook=_no_ext)
    except ProtocolError:
        raise
    except Exception as err:  # msgpack raises several types for broken input
        raise ProtocolError("malformed", f"not a msgpack message: {type(err).__name__}: {err}") from None
    if not isinstance(message, dict):
        raise ProtocolError("malformed", f"a message is a msgpack map, got {type(message).__name__}")
    return message


def _no_ext(code, data):
    raise ProtocolError("malformed", f"msgpack extension types are not accepted (got type {code})")


def request(
    call: str, args: dict[str, Any] | None = None, *, request_id: str | None = None, token: str | None = None,
    session: str | None = None,
) -> dict:
    message = {"protocol": PROTOCOL, "v": PROTOCOL_VERSION, "id": request_id or new_id(), "call": call, "args": args or {}}
    if token:
        message["token"] = token
    if session:
        message["session"] = session
    return message


def reply_ok(request_id: str | None, session: str, result: dict[str, Any]) -> dict:
    return {"v": PROTOCOL_VERSION, "id": request_id, "session": session, "ok": True, "result": result}


def reply_error(request_id: str | None, session: str, code: str, message: str) -> dict:
    return {"v": PROTOCOL_VERSION, "id": request_id, "session": session, "ok": False, "error": {"code": code, "message": message}}


def validate_request(message: dict[str, Any]) -> tuple[str, str, dict[str, Any]]:
    """Check a decoded request's envelope and arguments; returns ``(id, call, args)``.

    The token is checked by the server, after the version (a client of another version gets told so
    first)."""
    if message.get("protocol") != PROTOCOL:
        raise ProtocolError("malformed", f"protocol must be {PROTOCOL!r}, got {message.get('protocol')!r}")
    version = message.get("v")
    if version != PROTOCOL_VERSION:
        raise ProtocolError("version", f"protocol version {version!r} is not served; this server speaks version {PROTOCOL_VERSION}")
    request_id = message.get("id")
    if not (isinstance(request_id, str) and 0 < len(request_id) <= 64):
        raise ProtocolError("malformed", f"request id must be a string of 1-64 characters, got {request_id!r}")
    session = message.get("session")
    if session is not None and not (isinstance(session, str) and 0 < len(session) <= 64):
        raise ProtocolError("malformed", f"session must be a string of 1-64 characters, got {session!r}")
    call = message.get("call")
    if not isinstance(call, str) or call not in CALLS:
        raise ProtocolError("unknown_call", f"unknown call {call!r}; calls: {sorted(CALLS)}")
    args = message.get("args", {})
    if not isinstance(args, dict):
        raise ProtocolError("bad_args", f"args of {call!r} must be a map, got {type(args).__name__}")
    wanted = CALLS[call]
    extra = sorted(set(args) - set(wanted))
    missing = sorted(set(wanted) - set(args))
    if extra or missing:
        raise ProtocolError("bad_args", f"{call!r} takes args {sorted(wanted)}; missing {missing}, unexpected {extra}")
    clean: dict[str, Any] = {}
    for name, kind in wanted.items():
        value = args[name]
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ProtocolError("bad_args", f"{call}.{name} must be a finite number, got {value!r}")
            value = float(value)
        elif kind is bool and not isinstance(value, bool):
            raise ProtocolError("bad_args", f"{call}.{name} must be true or false, got {value!r}")
        clean[name] = value
    return request_id, call, clean


# ---------------------------------------------------------------------- images
def pack_image(image: np.ndarray) -> dict[str, Any]:
    image = np.ascontiguousarray(image, dtype=np.uint8)
    return {"shape": list(image.shape), "dtype": "uint8", "data": image.tobytes()}


def unpack_image(packed: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A packed image that must have ``shape``; :class:`ProtocolError` otherwise."""
    if not (isinstance(packed, dict) and packed.get("dtype") == "uint8" and isinstance(packed.get("data"), bytes)):
        raise ProtocolError("malformed", "an image is a map with dtype 'uint8' and bytes data")
    if tuple(packed.get("shape", ())) != tuple(shape):
        raise ProtocolError("malformed", f"image has shape {packed.get('shape')}, expected {list(shape)}")
    if len(packed["data"]) != int(np.prod(shape)):
        raise ProtocolError("malformed", f"image data has {len(packed['data'])} bytes, shape {list(shape)} needs {int(np.prod(shape))}")
    return np.frombuffer(packed["data"], dtype=np.uint8).reshape(shape).copy()


def pack_mask(mask: np.ndarray) -> dict[str, Any]:
    mask = np.asarray(mask, dtype=bool)
    return {"shape": list(mask.shape), "dtype": "bits", "data": np.packbits(mask, axis=None).tobytes()}


def unpack_mask(packed: Any, shape: tuple[int, int]) -> np.ndarray:
    if not (isinstance(packed, dict) and packed.get("dtype") == "bits" and isinstance(packed.get("data"), bytes)):
        raise ProtocolError("malformed", "a mask is a map with dtype 'bits' and bytes data")
    if tuple(packed.get("shape", ())) != tuple(shape):
        raise ProtocolError("malformed", f"mask has shape {packed.get('shape')}, expected {list(shape)}")
    count = int(np.prod(shape))
    bits = np.unpackbits(np.frombuffer(packed["data"], dtype=np.uint8), count=count) if len(packed["data"]) * 8 >= count else None
    if bits is None:
        raise ProtocolError("malformed", f"mask data has {len(packed['data'])} bytes, too few for shape {list(shape)}")
    return bits.astype(bool).reshape(shape)
