"""The whole client/server loop with the physical simulator behind the server (the sim driver:
SAPIEN Panda + Newton towel), each server a real process on 127.0.0.1."""

import subprocess
import sys
import threading
import time

import pytest
from helpers import ROOT, free_port
from torchrl.envs.utils import check_env_specs

from envs import make_env
from envs.hardware.client import FoldServerClient, FoldServerError
from foldrl.data.dataset import FoldDataset

RES = 64
SIM = ["--driver=sim", "--sim_backend=sapien", f"--resolution={RES}"]


def _length(path) -> int:
    try:
        return len(FoldDataset.open(path))
    except (FileNotFoundError, ValueError, OSError):
        return 0


def _collect(address: str, out) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "recipes/collect.py", "--env.backend=hardware", f"--env.resolution={RES}", f"--env.server={address}",
         "--size=6", "--soft_reset_every=3", f"--out={out}", "--sheet_transitions=0", "--progress=false"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_collection_through_the_server_keeps_every_fold_when_the_server_is_killed_and_resumes(fold_server, tmp_path):
    port = free_port()
    server, address = fold_server(*SIM, port=port)
    env = make_env("hardware", resolution=RES, server=address)
    check_env_specs(env)
    env.close()

    out = tmp_path / "data"
    run = _collect(address, out)
    deadline = time.monotonic() + 300
    while _length(out) < 2:
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, "collection made no progress"
        time.sleep(0.2)
    server.kill()  # mid-collection: the next fold or picture is in flight or about to be
    killed_at = _length(out)
    fold_server(*SIM, port=port)  # the robot side comes back (a new session)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 3, err
    assert "restarted" in err or "no answer" in err, err
    assert "resume" in err
    kept = _length(out)
    assert 2 <= killed_at <= kept < 6
    first = FoldDataset.open(out)[:kept].clone()

    rerun = _collect(address, out)
    _, err = rerun.communicate(timeout=400)
    assert rerun.returncode == 0, err
    data = FoldDataset.open(out)
    assert len(data) == 6 and data.complete
    again = data[:kept]
    for key in (("pixels",), ("action",), ("next", "pixels"), ("next", "fold_status")):
        assert (again[key] == first[key]).all(), key  # every fold completed before the kill is kept as it was
    sessions = data.metadata["sessions"]
    assert len(sessions) == 2 and sessions[1]["transitions_before"] == kept
    assert data.metadata["settings"]["env"]["backend"] == "hardware"


def test_abort_stops_a_running_fold_and_a_second_motion_is_refused_as_busy(fold_server):
    _, address = fold_server(*SIM)
    mover = FoldServerClient(address)
    mover.call("flat_reset", {"jittered": False})
    mover.call("observe")
    result = {}
    fold = threading.Thread(
        target=lambda: result.update(mover.call("fold", {"row": RES / 2, "col": RES * 0.12, "angle": 0.0, "distance": 0.26}))
    )
    fold.start()
    other = FoldServerClient(address)
    deadline = time.monotonic() + 30
    while not other.call("status")["busy"]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    with pytest.raises(FoldServerError, match="busy"):
        other.call("home")
    time.sleep(0.5)  # the arm is under way
    assert other.call("abort") == {"aborted": True}
    fold.join(60)
    assert result["status"] == "aborted", result
    assert result["seconds"] < 6.0  # a whole 26 cm fold with settling takes longer
    assert other.call("status")["busy"] is False
    assert other.call("observe")["pixels"]["shape"] == [RES, RES, 3]  # and it serves on
    mover.close()
    other.close()
