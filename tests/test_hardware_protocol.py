"""The fold server and client over real loopback sockets (server as a real process, the analytic
world behind its sim driver so that these run in seconds): specs, folds, refusals, tokens,
calibration checks, resent requests, abort."""

import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import zmq
from helpers import RES, ROOT, free_port
from torchrl.envs.utils import check_env_specs

from envs import FoldStatus, fold_action, make_env, reset_request
from envs.hardware import protocol as P
from envs.hardware.calibration import Calibration
from envs.hardware.client import FoldServerClient, FoldServerError, FoldServerRestarted

SIM = ["--driver=sim", "--sim_backend=ideal", f"--resolution={RES}"]


def raw_call(address: str, payload: bytes, timeout_ms: int = 5000) -> dict:
    """Send raw bytes as one REQ message and decode the reply."""
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(address)
    try:
        s.send(payload)
        assert s.poll(timeout_ms), "the server did not answer"
        return msgpack.unpackb(s.recv(), raw=False)
    finally:
        s.close(0)


def req(call: str, args=None, **over) -> bytes:
    m = P.request(call, args)
    m.update(over)
    return msgpack.packb(m, use_bin_type=True)


def status_session(address: str) -> str:
    return raw_call(address, req("status"))["session"]


def test_client_env_specs_and_fold_match_the_world_behind_the_server(fold_server):
    server, address = fold_server(*SIM)
    env = make_env("hardware", resolution=RES, server=address)
    check_env_specs(env)
    local = make_env("ideal", resolution=RES, seed=0)
    action = fold_action(RES / 2, RES * 0.2, 0.0, 0.13)
    masks = []
    for e in (env, local):
        td = e.reset(reset_request("flat"))
        td["action"] = action
        out = e.step(td)
        assert int(out["next", "fold_status"]) == FoldStatus.OK
        masks.append((td["fabric_mask"].numpy(), out["next", "fabric_mask"].numpy(), out["next", "pixels"].numpy()))
    (before_hw, after_hw, pix_hw), (before_local, after_local, pix_local) = masks
    assert (before_hw == before_local).all()
    # the same fold through the wire as in-process: identical pictures and masks
    assert (after_hw == after_local).all() and (pix_hw == pix_local).all()
    assert after_hw.sum() < before_hw.sum()  # folding a flap halves that part of the towel
    # the fold took the left edge over to the right: the left columns emptied
    assert before_hw[:, : int(RES * 0.15)].any() and not after_hw[:, : int(RES * 0.15)].any()
    env.close()


def test_bad_input_gets_a_clear_refusal_and_the_server_keeps_serving(fold_server):
    server, address = fold_server(*SIM)
    cases = {
        b"\xc1not msgpack": ("malformed", "msgpack"),
        msgpack.packb([1, 2, 3]): ("malformed", "map"),
        msgpack.packb({"x": msgpack.ExtType(5, b"code")}): ("malformed", "extension"),
        req("status", protocol="other"): ("malformed", "protocol"),
        req("status", v=2): ("version", "version 2"),
        req("launch_missiles"): ("unknown_call", "launch_missiles"),
        req("fold", {"row": 1.0, "col": 2.0, "angle": 0.0}): ("bad_args", "distance"),
        req("fold", {"row": float("nan"), "col": 2.0, "angle": 0.0, "distance": 0.1}): ("bad_args", "row"),
        req("fold", {"row": "1", "col": 2.0, "angle": 0.0, "distance": 0.1}): ("bad_args", "row"),
        req("fold", {"row": 1.0, "col": 2.0, "angle": 0.0, "distance": 0.1, "speed": 9.0}): ("bad_args", "speed"),
        req("flat_reset", {"jittered": 1}): ("bad_args", "jittered"),
        req("status", padding=b"x" * (P.MAX_REQUEST_BYTES + 10)): ("too_large", "exceeds"),
    }
    for payload, (code, word) in cases.items():
        reply = raw_call(address, payload)
        assert reply["ok"] is False, payload[:40]
        assert reply["error"]["code"] == code, reply
        assert word in reply["error"]["message"], reply
    # out-of-workspace and off-image folds are refused with the reason; nothing moved
    client = FoldServerClient(address)
    before = P.unpack_image(client.call("observe")["pixels"], (RES, RES, 3))
    far = client.call("fold", {"row": RES / 2, "col": RES / 2, "angle": 0.0, "distance": 0.34})
    assert far["status"] == "out_of_workspace" and "safety box" in far["reason"], far
    off = client.call("fold", {"row": -5.0, "col": 3.0, "angle": 0.0, "distance": 0.1})
    assert off["status"] == "out_of_workspace" and "outside the" in off["reason"], off
    after = P.unpack_image(client.call("observe")["pixels"], (RES, RES, 3))
    assert (before == after).all()
    # and it still serves
    status = client.call("status")
    assert status["driver"] == "sim" and status["resolution"] == RES and not status["busy"]
    assert server.proc.poll() is None
    client.close()


def test_a_token_is_required_when_set_and_for_non_loopback_binds(fold_server, tmp_path):
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n")
    server, address = fold_server(*SIM, f"--token_file={token_file}")
    assert raw_call(address, req("status"))["error"]["code"] == "auth"
    wrong = raw_call(address, req("status", token="guess"))
    assert wrong["error"]["code"] == "auth" and "wrong token" in wrong["error"]["message"]
    assert raw_call(address, req("status", token="s3cret-token"))["ok"] is True
    with pytest.raises(FoldServerError, match="auth"):
        make_env("hardware", resolution=RES, server=address, token="guess")
    env = make_env("hardware", resolution=RES, server=address, token="s3cret-token")
    assert env.reset(reset_request("flat"))["fabric_mask"].any()
    env.close()
    # binding beyond loopback without a token is refused at start
    run = subprocess.run(
        [sys.executable, "-m", "envs.hardware.server", *SIM, "--bind=0.0.0.0", "--port=1"], cwd=ROOT,
        capture_output=True, text=True, timeout=120, env={k: v for k, v in __import__("os").environ.items() if k != "FOLDRL_SERVER_TOKEN"},
    )
    assert run.returncode == 2 and "token" in run.stderr, run.stderr


def test_client_and_server_refuse_a_calibration_for_another_image_size(fold_server, tmp_path):
    from envs.camera import CameraModel

    calib = Calibration.exact(CameraModel(resolution=100)).save(tmp_path / "calib100.json")
    run = subprocess.run(
        [sys.executable, "-m", "envs.hardware.server", *SIM, f"--calibration={calib}", "--port=1"], cwd=ROOT,
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2 and "100x100" in run.stderr and f"{RES}x{RES}" in run.stderr, run.stderr
    _, address = fold_server(*SIM)
    with pytest.raises(ValueError, match=rf"calibrated for {RES}x{RES}.*configured for 100x100"):
        make_env("hardware", resolution=100, server=address)
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"format": "foldrl-calibration", "version": 1, "frame_shape": [64, 64]}))
    run = subprocess.run(
        [sys.executable, "-m", "envs.hardware.server", *SIM, f"--calibration={broken}", "--port=1"], cwd=ROOT,
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2 and "broken.json" in run.stderr, run.stderr


def test_a_resent_fold_is_answered_from_the_record_not_run_twice(fold_server):
    _, address = fold_server(*SIM)
    client = FoldServerClient(address)
    client.call("flat_reset", {"jittered": False})
    client.call("observe")
    fold = P.request("fold", {"row": RES / 2, "col": RES * 0.2, "angle": 0.0, "distance": 0.13})
    first = raw_call(address, P.encode(fold))
    image_once = P.unpack_image(client.call("observe")["pixels"], (RES, RES, 3))
    again = raw_call(address, P.encode(fold))  # the same id, as after a timeout
    assert again == first and first["result"]["status"] == "ok"
    image_after = P.unpack_image(client.call("observe")["pixels"], (RES, RES, 3))
    assert (image_once == image_after).all()  # a second fold of the same flap would have changed it
    client.close()


def test_a_motion_planned_before_a_server_restart_is_refused_and_nothing_moves(fold_server):
    port = free_port()
    first, address = fold_server(*SIM, port=port)
    client = FoldServerClient(address)
    client.call("flat_reset", {"jittered": False})
    client.call("observe")  # the client now plans on this session's picture
    first.kill()
    fold_server(*SIM, port=port)  # the robot side comes back as a new session
    fold = {"row": RES / 2, "col": RES * 0.2, "angle": 0.0, "distance": 0.13}
    with pytest.raises(FoldServerRestarted, match="restarted"):
        client.call("fold", fold)
    other = FoldServerClient(address)
    status = other.call("status")
    assert status["folds_run"] == 0 and status["busy"] is False  # the stale fold never reached the arm
    stale = raw_call(address, req("fold", fold, session="0" * 32))
    assert stale["ok"] is False and stale["error"]["code"] == "stale_session", stale
    assert "0" * 32 in stale["error"]["message"]
    bad = raw_call(address, req("fold", fold, session=7))
    assert bad["error"]["code"] == "malformed" and "session" in bad["error"]["message"], bad
    assert other.call("status")["folds_run"] == 0
    current = raw_call(address, req("fold", fold, session=status_session(address)))
    assert current["ok"] and current["result"]["status"] == "ok", current  # its own session is served
    assert other.call("status")["folds_run"] == 1
    client.close()
    other.close()


def test_the_recipes_run_unchanged_on_the_hardware_backend(fold_server, tmp_path):
    """collect -> train -> evaluate (recipes/dqn_scaled.py, tiny preset) and recipes/evaluate.py, every
    fold and picture through the server."""
    _, address = fold_server(*SIM)
    out, data = tmp_path / "run", tmp_path / "data"
    hw = ["--collect.env.backend=hardware", f"--collect.env.server={address}", f"--collect.env.resolution={RES}"]
    quiet = ["--collect.progress=false", "--train.progress=false", "--eval.progress=false"]
    env = {**__import__("os").environ, "WANDB_MODE": "disabled"}
    run = subprocess.run([sys.executable, "recipes/dqn_scaled.py", "--preset=tiny", *hw, f"--out={out}", f"--collect.out={data}", *quiet],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr
    assert "`scaled` on `hardware` at" in (out / "results.md").read_text()
    assert json.loads((data / "metadata.json").read_text())["transitions"] == 40
    ev = subprocess.run(
        [sys.executable, "recipes/evaluate.py", f"--checkpoint={out / 'train' / 'checkpoint.pt'}", "--env.backend=hardware",
         f"--env.server={address}", f"--env.resolution={RES}", "--eval.trials=1", "--eval.max_folds=1", "--eval.goals=triangle",
         f"--out={tmp_path / 'ev'}", "--eval.progress=false"],
        cwd=ROOT, capture_output=True, text=True, timeout=600, env=env,
    )
    assert ev.returncode == 0, ev.stderr
    assert "on `hardware`" in ev.stdout and "| triangle |" in ev.stdout
    # a server that is gone: a clear error, not a traceback
    gone = subprocess.run(
        [sys.executable, "recipes/collect.py", "--env.backend=hardware", "--env.server=tcp://127.0.0.1:1",
         f"--env.resolution={RES}", "--size=3", f"--out={tmp_path / 'gone'}", "--progress=false"],
        cwd=ROOT, capture_output=True, text=True, timeout=200, env=env,
    )
    assert gone.returncode == 3 and "no answer from the fold server at tcp://127.0.0.1:1" in gone.stderr, gone.stderr


def test_the_default_safety_limits_allow_every_fold_of_the_goal_library():
    """The server once refused the triangle's 0.40 m diagonal fold (cap 0.35 m), so its goal could not be made."""
    from envs.goals import GOALS
    from envs.hardware.safety import SafetyLimits

    limits = SafetyLimits(x=(-1.0, 1.0), y=(-1.0, 1.0), z=(-1.0, 1.0))
    longest = max(f.distance for g in GOALS.values() for f in g.for_towel(0.30))
    assert 0.39 < longest <= limits.max_fold_distance
    assert limits.check([[0.0, 0.0, 0.0]], distance=longest) is None
    assert "exceeds the configured maximum" in limits.check([[0.0, 0.0, 0.0]], distance=limits.max_fold_distance + 0.01)


def _fuzzed_messages(rng, token: str, n: int):
    """``n`` requests: random bytes, valid folds (inside and outside the safety box), and valid
    requests mutated (a key dropped or retyped, the token wrong or missing, bytes flipped)."""
    junk = [None, True, -1, 2**63 - 1, -(2**63), float("nan"), float("inf"), "x" * 70, [], {}, b"\x00", {"a": [1]}, 1.5]

    def fold_args():  # half on the towel with a modest distance, half anywhere
        inner = rng.random() < 0.5
        lo, hi = (0.3 * RES, 0.7 * RES) if inner else (-20, RES + 20)
        return {"row": float(rng.uniform(lo, hi)), "col": float(rng.uniform(lo, hi)), "angle": float(rng.uniform(-7, 7)),
                "distance": float(rng.uniform(0.02, 0.1) if inner else rng.uniform(-0.1, 0.6))}

    for i in range(n):
        kind = rng.integers(6)
        m = P.request(str(rng.choice(["fold", "fold", "status", "observe", "abort", "home", "nuke"])), None)
        m["id"] = f"fuzz-{i}"
        m["token"] = token
        if m["call"] == "fold":
            m["args"] = fold_args()
        if kind == 0:
            yield bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
            continue
        if kind == 1:  # a key dropped, or set to junk
            key = str(rng.choice(list(m)))
            if rng.random() < 0.5:
                del m[key]
            else:
                m[key] = junk[rng.integers(len(junk))]
        elif kind == 2 and m.get("args"):  # an argument retyped or dropped
            arg = str(rng.choice(list(m["args"])))
            if rng.random() < 0.7:
                m["args"][arg] = junk[rng.integers(len(junk))]
            else:
                del m["args"][arg]
        elif kind == 3:  # the token wrong or missing
            if rng.random() < 0.7:
                m["token"] = str(rng.choice(["", "guess", token + "x", token[:-1]]))
            else:
                del m["token"]
        payload = msgpack.packb(m, use_bin_type=True)
        if kind == 4:  # bytes flipped
            raw = bytearray(payload)
            for at in rng.integers(0, len(raw), int(rng.integers(1, 4))):
                raw[at] = int(rng.integers(256))
            payload = bytes(raw)
        yield payload  # kind 5: as built, valid


def _valid_fold(payload: bytes, token: str) -> bool:
    """Whether the server must run this request as a fold, by the protocol's own rules."""
    try:
        m = msgpack.unpackb(payload, raw=False)
        if not isinstance(m, dict):
            return False
        _, call, _ = P.validate_request(m)
    except Exception:
        return False
    return call == "fold" and m.get("token") == token


def test_a_thousand_fuzzed_messages_run_only_valid_authenticated_folds_inside_the_box(fold_server, tmp_path):
    """1000 random or mutated messages to a real server process with a token: every one is answered,
    the server keeps serving, and the driver runs exactly the authenticated, schema-valid folds whose
    plan lies inside the safety box (counted by the server, checked against the replies)."""
    token = "fuzz-token-0123"
    (tmp_path / "token").write_text(token)
    server, address = fold_server(*SIM, f"--token_file={tmp_path / 'token'}")
    rng = np.random.default_rng(0)
    ran, refused_valid, answered, seen = 0, 0, 0, set()
    for payload in _fuzzed_messages(rng, token, 1000):
        reply = raw_call(address, payload, timeout_ms=30000)
        answered += 1
        assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool), reply
        valid = _valid_fold(payload, token)
        if reply["ok"] and "status" in reply.get("result", {}) and valid and reply["id"] not in seen:
            seen.add(reply["id"])  # a resent id is answered from the record, not run again
            status = reply["result"]["status"]
            if status in ("out_of_workspace", "no_op"):
                refused_valid += 1
            else:
                ran += 1
        if not valid and reply["ok"]:
            m = msgpack.unpackb(payload, raw=False)
            assert m.get("call") != "fold" and m.get("token") == token, m  # only valid non-fold calls succeed
    status = raw_call(address, req("status", token=token))
    assert status["ok"] and server.proc.poll() is None and answered == 1000
    assert status["result"]["folds_run"] == ran  # nothing else reached the driver
    assert ran >= 5 and refused_valid >= 5  # the fuzz did run folds, and refused some valid ones outside the box
