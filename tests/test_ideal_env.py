import functools
import math

import numpy as np
import pytest
import torch
from helpers import RES, value
from tensordict import TensorDict
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from envs import FoldStatus, ResetMode, fold_action, make_env
from envs.ideal import IdealFoldEnv
from foldrl.agent.policies import RandomFoldPolicy


def step(env, td, x, y, angle, distance):
    r, c = env.camera.world_to_pixel(x, y)
    td["action"] = fold_action(float(r), float(c), angle, distance)
    return env.step(td)["next"]


def reset(env, mode):
    return env.reset(TensorDict({"reset_mode": torch.tensor(int(mode))}, batch_size=[]))


def test_check_env_specs(env):
    check_env_specs(env)


def test_check_env_specs_at_paper_resolution():
    e = make_env("ideal", resolution=200, seed=1)
    check_env_specs(e)
    assert e.observation_spec["pixels"].shape == (200, 200, 3)


def test_fold_across_centre_line_halves_mask_area(env):
    td = reset(env, ResetMode.FLAT)
    area0 = int(td["fabric_mask"].sum())
    out = step(env, td, 0.075, 0.0, math.pi, 0.15)  # right half over the left: crease at x = 0
    assert int(out["fold_status"]) == FoldStatus.OK
    area1 = int(out["fabric_mask"].sum())
    assert area1 == pytest.approx(area0 / 2, rel=0.03)
    layers = env.layer_count()
    cols = np.nonzero(layers.any(axis=0))[0]
    # everything left of the crease is two layers, nothing remains right of it
    x, _ = env.camera.pixel_to_world(0, cols)
    assert x.max() < env.camera.pixel_size
    assert (layers[layers > 0] == 2).mean() > 0.97


def test_two_layer_region_renders_differently_from_one_layer(env):
    td = reset(env, ResetMode.FLAT)
    out = step(env, td, 0.12, 0.0, math.pi, 0.10)  # a 5 cm strip of the right edge over
    layers = env.layer_count()
    v = value(out["pixels"].numpy())
    mask = out["fabric_mask"].numpy()
    one = (layers == 1) & mask
    two = (layers == 2) & mask
    assert one.sum() > 100 and two.sum() > 50
    # both are fabric to the colour mask, but two layers are clearly darker than one
    assert np.median(v[one]) - np.median(v[two]) > env.success_measure.shade_tolerance
    assert mask[layers > 0].mean() > 0.99 and not mask[layers == 0].any()


def test_stacking_order_is_kept(env):
    td = reset(env, ResetMode.FLAT)
    td = step(env, td, 0.075, 0.0, math.pi, 0.15)  # fold in half: 2 layers
    td = step(env, td, -0.075, 0.075, 1.5 * math.pi, 0.15)  # in half again: 4 layers
    assert env.layer_count().max() == 4
    before = td["pixels"].clone()
    # picking off the towel is a valid no-op that changes nothing
    out = step(env, td, 0.12, 0.12, math.pi, 0.13)
    assert int(out["fold_status"]) == FoldStatus.NO_OP
    assert torch.equal(out["pixels"], before)


def test_a_pick_on_the_edge_of_a_folded_corner_grasps_it_at_the_paper_resolution():
    # the double triangle's second pick lies on the first fold's crease (the triangle's edge); where
    # that point's pixel rounds off the sheet it was a NO_OP (the analytic calibration at 200 px once
    # counted 3 of 20 double triangles failed so)
    e = make_env("ideal", resolution=200, seed=0)
    td = reset(e, ResetMode.FLAT)
    td = step(e, td, 0.14, -0.14, 0.75 * math.pi, 0.396)  # bottom-right corner over the diagonal y = x
    layers = e.layer_count()
    on_edge = []
    for t in np.linspace(0.10, 0.14, 401):  # points of the crease whose pixel shows no fabric
        r, c = e.camera.world_to_pixel(t, t)
        if layers[int(round(float(r))), int(round(float(c)))] == 0:
            on_edge.append(float(t))
    assert on_edge, "no crease point rounds off the sheet at 200 px: the case this test is about"
    before = td["pixels"].clone()
    out = step(e, td, on_edge[0], on_edge[0], 1.25 * math.pi, 0.1)
    assert int(out["fold_status"]) == FoldStatus.OK
    assert not torch.equal(out["pixels"], before)
    assert e.layer_count().max() == 4
    # a pick 1.4 pixels off that edge still misses the sheet
    t, p = on_edge[0], e.camera.pixel_size
    out = step(e, out, t + p, t - p, 1.25 * math.pi, 0.1)
    assert int(out["fold_status"]) == FoldStatus.NO_OP


def test_zero_distance_is_noop(env):
    td = reset(env, ResetMode.FLAT)
    out = step(env, td, 0.0, 0.0, 0.0, 0.0)
    assert int(out["fold_status"]) == FoldStatus.NO_OP
    assert torch.equal(out["pixels"], td["pixels"])


@pytest.mark.parametrize(
    "action, match",
    [
        ([float("nan"), 10, 0, 0.1], "row=nan"),
        ([10, 10, 0, float("inf")], "distance=inf"),
        ([-3, 10, 0, 0.1], "outside the 64x64 image"),
        ([10, 70, 0, 0.1], "outside the 64x64 image"),
        ([10, 10, 0, -0.1], "distance must be in"),
    ],
)
def test_bad_actions_are_refused_with_the_value(env, action, match):
    td = env.reset()
    td["action"] = torch.tensor(action, dtype=torch.float32)
    with pytest.raises(ValueError, match=match):
        env.step(td)


def test_save_and_restore_state_reproduces_exactly(env):
    td = reset(env, ResetMode.SOFT)
    td = step(env, td, 0.0, 0.02, 0.3, 0.1)
    state = env.get_state()
    image = td["pixels"].clone()
    step(env, td, 0.02, -0.02, 2.0, 0.13)
    env.set_state(state)
    again = reset(env, ResetMode.KEEP)
    assert torch.equal(again["pixels"], image)
    other = make_env("ideal", resolution=32)
    with pytest.raises(ValueError, match="points"):
        other.set_state(state)


def test_reset_modes(env):
    flat = reset(env, ResetMode.FLAT)
    assert torch.equal(reset(env, ResetMode.FLAT)["pixels"], flat["pixels"])
    jittered = reset(env, ResetMode.FLAT_JITTERED)
    assert not torch.equal(jittered["pixels"], flat["pixels"])
    # a small rigid motion: same area up to rasterisation
    assert int(jittered["fabric_mask"].sum()) == pytest.approx(int(flat["fabric_mask"].sum()), rel=0.05)
    softs = [reset(env, ResetMode.SOFT) for _ in range(4)]
    for s in softs:
        assert s["fabric_mask"].any() and int(s["fold_count"]) == 0
    assert len({s["pixels"].numpy().tobytes() for s in softs}) == 4  # randomness from the landing
    kept = reset(env, ResetMode.KEEP)
    assert torch.equal(kept["pixels"], softs[-1]["pixels"])
    with pytest.raises(ValueError, match="unknown reset mode 'sideways'"):
        ResetMode.parse("sideways")


def test_truncation_after_max_folds():
    e = make_env("ideal", resolution=RES, max_folds=3, seed=0)
    rollout = e.rollout(10, RandomFoldPolicy(seed=0), break_when_any_done=True)
    assert rollout.shape[0] == 3
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "truncated"][:-1].any()


def test_goal_reward_and_termination(env):
    td = reset(env, ResetMode.FLAT)
    goal = step(env, td, 0.075, 0.0, math.pi, 0.15)["pixels"]
    td = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.FLAT_JITTERED)), "goal_pixels": goal}, []))
    assert torch.equal(td["goal_pixels"], goal) and not td["success"].item()
    out = env.step(td.set("action", fold_action(*map(float, env.camera.world_to_pixel(0.075, 0.0)), math.pi, 0.15)))
    nxt = out["next"]
    assert nxt["success"].item() and nxt["terminated"].item() and nxt["reward"].item() == 1.0
    assert nxt["iou"].item() > 0.9
    # without a goal: no reward, goal_pixels are zeros
    td = env.reset()
    assert not td["goal_pixels"].any() and td["iou"].item() == 0.0


def test_parallel_env_rollout():
    penv = ParallelEnv(2, [functools.partial(make_env, "ideal", resolution=32, seed=s) for s in (1, 2)])
    try:
        rollout = penv.rollout(4, RandomFoldPolicy(seed=0))
        assert rollout.batch_size == torch.Size([2, 4])
        assert rollout["next", "pixels"].dtype == torch.uint8
        assert (rollout["next", "fold_status"] == FoldStatus.OK).float().mean() > 0.5
    finally:
        penv.close()


def test_points_are_dense_enough_for_hole_free_rendering():
    e = IdealFoldEnv(resolution=RES)
    td = reset(e, ResetMode.FLAT_JITTERED)
    td = step(e, td, 0.05, 0.03, 0.7, 0.13)
    layers = e.layer_count()
    import cv2

    filled = cv2.morphologyEx((layers > 0).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
    assert ((layers > 0) == filled).mean() > 0.999  # no pinholes inside the towel
    with pytest.raises(ValueError, match="points_per_pixel"):
        IdealFoldEnv(resolution=RES, points_per_pixel=1.0)
