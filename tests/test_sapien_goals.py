"""Slow: every paper goal's fold program, executed by the simulated robot, reaches its goal (made by the
same program from the flat towel) by the success measure in at least 9 of 10 jittered flat starts, and
the flat start itself does not count as the goal.

    ./test.sh --slow -k sapien_goals -s   # ~10 min on the 2-core CPU machine; -s prints each goal's count
"""

import pytest

from envs import ResetMode, make_env, reset_request
from envs.goals import PAPER_GOALS, make_goal, run_program

pytestmark = pytest.mark.slow

RES = 64
TRIALS = 10


@pytest.fixture(scope="module")
def sim():
    e = make_env("sapien", resolution=RES, seed=1)
    yield e
    e.close()


@pytest.mark.parametrize("name", PAPER_GOALS)
def test_goal_program_succeeds_in_nine_of_ten_trials(sim, name):
    goal = make_goal(sim, name).pixels
    results = [run_program(sim, name, reset=ResetMode.FLAT_JITTERED, goal_pixels=goal).final for _ in range(TRIALS)]
    successes = sum(bool(r["success"]) for r in results)
    mismatches = [round(float(r["goal_mismatch"]), 3) for r in results]
    print(f"\n{name}: {successes}/{TRIALS} successes, mismatches {mismatches}")
    assert successes >= 9, f"{name}: {successes}/{TRIALS} successes, mismatches {mismatches}"
    start = sim.reset(reset_request(ResetMode.FLAT_JITTERED, goal))
    assert not start["success"].item(), f"{name}: the flat start counts as the goal ({float(start['goal_mismatch']):.3f})"
