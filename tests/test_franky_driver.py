"""The franky driver's fold sequence against franky-sim (a simulated Franka speaking libfranka's
network protocol) on loopback: the motions and gripper calls really execute in franky-sim's MuJoCo arm.

Limitation of franky-sim 1.0.4, stated here because the test depends on it: external forces are
always reported as zero, so the contact step (descend until the vertical force exceeds the
threshold) never triggers and the descent always runs to its deepest target, ``table_z -
press_depth``. On a real arm it stops at the cloth. The reported end-effector pose equals the
commanded one, so the positions checked below show what was commanded and executed by the
simulator's controller, not an independent measurement.
"""

import importlib.util
import math
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

franky = pytest.importorskip("franky", reason="franky-control is not installed (pip install franky-control)")
if importlib.util.find_spec("franky_sim") is None:
    pytest.skip("franky-sim is not installed (pip install franky-sim): the franky driver test needs it", allow_module_level=True)

from envs.hardware.drivers import FrankyDriver  # noqa: E402

TABLE_Z = 0.10  # a virtual table top in franky-sim's world (it has none)


@pytest.fixture(scope="module")
def franky_sim(tmp_path_factory):
    """franky-sim on loopback (TCP 1337/1338; one client at a time)."""
    log = tmp_path_factory.mktemp("franky") / "franky_sim.log"
    with open(log, "w") as out:
        sim = subprocess.Popen(
            [sys.executable, "-c", "import sys; from franky_sim.run_server import main; sys.exit(main())",
             "-s", "mujoco", "--hostname", "127.0.0.1"],
            stdout=out, stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 120
        while "Connect to the server" not in log.read_text():
            assert sim.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        yield sim
    finally:
        sim.terminate()
        sim.wait(20)


@pytest.fixture(scope="module")
def driver(franky_sim):
    d = FrankyDriver("127.0.0.1", table_z=TABLE_Z, dynamics=0.5, realtime_ignore=True)
    yield d
    d.close()


def test_a_fold_from_the_client_env_through_the_server_moves_the_franky_sim_arm(franky_sim, fold_server, tmp_path):
    """Client env -> fold server (franky driver, a still picture as its camera) -> franky-sim."""
    from envs import FoldStatus, fold_action, make_env, reset_request
    from envs.camera import CameraModel
    from envs.hardware.calibration import Calibration

    res = 64
    picture = make_env("ideal", resolution=res).reset(reset_request("flat"))["pixels"].numpy()
    image = tmp_path / "towel.png"
    cv2.imwrite(str(image), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    exact = Calibration.exact(CameraModel(resolution=res))
    cal = Calibration(**{**exact.__dict__, "workspace_centre": (0.45, 0.0), "table_z": TABLE_Z, "created": exact.created})
    cal.homography = (np.array([[1, 0, 0.45], [0, 1, 0], [0, 0, 1]]) @ np.asarray(exact.homography)).tolist()
    cal_file = cal.save(tmp_path / "calibration.json")
    server, address = fold_server(
        "--driver=franky", "--robot=127.0.0.1", "--realtime_ignore", "--dynamics=0.5", f"--camera=image:{image}",
        f"--calibration={cal_file}", f"--resolution={res}",
    )
    env = make_env("hardware", resolution=res, server=address)
    with pytest.raises(RuntimeError, match="flat_jittered reset failed on the robot: aborted: .*--operator=console"):
        env.reset()  # the default reset is flat: the server was started without an operator
    td = env.reset(reset_request("keep"))  # the arm goes to the observation pose, the picture is taken
    assert (td["pixels"].numpy() == picture).all() and td["fabric_mask"].any()
    td["action"] = fold_action(res / 2, res * 0.15, 0.0, 0.13)
    out = env.step(td)
    assert int(out["next", "fold_status"]) == FoldStatus.OK, env.last_fold
    assert env.last_fold["seconds"] > 1.0  # the arm really moved: approach, descent, carry, release, home
    health = env.client.call("status")["health"]
    assert health["last_contact_z"] == pytest.approx(TABLE_Z - 0.01, abs=0.003)  # franky-sim: no contact force
    td["action"] = fold_action(res / 2, res * 0.15, math.pi, 0.2)  # off the workspace's far side
    out = env.step(td)
    assert int(out["next", "fold_status"]) == FoldStatus.OUT_OF_WORKSPACE
    assert "safety box" in env.last_fold["reason"] and env.last_fold["seconds"] < 0.5
    env.close()
    server.stop()  # frees franky-sim for the driver tests below (one client at a time)


class Track:
    """Samples the end-effector position while a motion runs."""

    def __init__(self, robot) -> None:
        self.robot, self.points, self._on = robot, [], True
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while self._on:
            self.points.append(np.array(self.robot.current_cartesian_state.pose.end_effector_pose.translation))
            time.sleep(0.005)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._on = False
        self.thread.join()
        self.points = np.array(self.points)


def _near(points: np.ndarray, target, tol: float) -> bool:
    return bool((np.linalg.norm(points - np.asarray(target), axis=1) < tol).any())


def test_the_fold_sequence_runs_on_franky_sim(driver):
    assert driver.home() == ("ok", "")
    home = np.array(driver.robot.current_cartesian_state.pose.end_effector_pose.translation)
    pick = np.array([0.45, -0.06, TABLE_Z])
    plan = driver.plan_fold(pick, np.array([0.0, 1.0]), 0.13)
    place = plan.place
    driver.begin_motion()
    with Track(driver.robot) as track:
        outcome = driver.fold(plan)
    assert outcome == ("ok", ""), outcome
    pts = track.points
    # above the pick point, down to the contact search's deepest target (no force under franky-sim), lifted,
    # straight across to above the place point, lowered to the release height, retracted
    assert _near(pts, [*pick[:2], TABLE_Z + driver.approach_height], 0.005)
    assert driver.last_contact_z == pytest.approx(TABLE_Z - driver.press_depth, abs=0.003)
    assert pts[:, 2].min() == pytest.approx(TABLE_Z - driver.press_depth, abs=0.005)
    assert _near(pts, [*place[:2], TABLE_Z + driver.release_height], 0.005)
    lifted = pts[pts[:, 2] > TABLE_Z + 0.045]
    assert _near(lifted, [*((pick + place) / 2)[:2], TABLE_Z + 0.052], 0.01)  # the carry at the lift height (0.4 x 13 cm)
    # back at the observation pose (franky-sim's MuJoCo joints track a joint motion to ~0.06 rad; the pose
    # it reports is the commanded one), fingers open
    end = np.array(driver.robot.current_cartesian_state.pose.end_effector_pose.translation)
    assert np.linalg.norm(end - home) < 0.005
    assert driver.gripper.width > 0.07


def test_a_stop_request_aborts_the_fold_mid_motion(driver):
    assert driver.home() == ("ok", "")
    plan = driver.plan_fold(np.array([0.40, 0.05, TABLE_Z]), np.array([1.0, 0.0]), 0.2)
    driver.begin_motion()
    timer = threading.Timer(0.4, driver.stop)
    timer.start()
    t0 = time.monotonic()
    outcome = driver.fold(plan)
    assert outcome[0] == "aborted", outcome
    assert time.monotonic() - t0 < 2.0
    driver.begin_motion()
    assert driver.home() == ("ok", "")  # and it moves again afterwards


def test_flat_reset_without_an_operator_is_refused_with_the_reason(driver):
    status, reason = driver.flat_reset(jittered=True)
    assert status == "aborted" and "--operator=console" in reason
