"""The physical backend with the real simulators: SAPIEN renders, Newton VBD folds the towel.

One env (64 px) is shared by the module's tests; each test starts from its own reset.
"""

import copy
import math
from dataclasses import asdict

import numpy as np
import pytest
import torch
from helpers import RES, rigid_pose
from torchrl.envs.utils import check_env_specs

from envs import FoldStatus, ResetMode, fold_action, make_env, reset_request
from envs.appearance import locate_flat_towel
from envs.goals import fold_to_action, get_goal, make_goal, run_program
from envs.newton_cloth import ClothConfig, NewtonTowel


@pytest.fixture(scope="module")
def sim():
    e = make_env("sapien", resolution=RES, seed=0)
    yield e
    e.close()


def fold_at(env, td, x, y, angle, distance):
    r, c = env.camera.world_to_pixel(x, y)
    td["action"] = fold_action(float(r), float(c), angle, distance)
    return env.step(td)["next"]


def layers_at(towel, x, y):
    """How many of the towel's triangles cover the table point (x, y): its layers there."""
    q, t = towel.positions()[:, :2], towel.triangles
    a, b, c = q[t[:, 0]], q[t[:, 1]], q[t[:, 2]]
    p = np.array([x, y])

    def side(u, v, w):
        return (v[:, 0] - u[:, 0]) * (w[1] - u[:, 1]) - (v[:, 1] - u[:, 1]) * (w[0] - u[:, 0])

    d = np.stack([side(a, b, p), side(b, c, p), side(c, a, p)])
    return int((((d >= 0).all(axis=0)) | ((d <= 0).all(axis=0))).sum())


def test_check_env_specs(sim):
    check_env_specs(sim)


def test_flat_towel_fills_the_expected_pixels(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    mask = td["fabric_mask"].numpy()
    rows, cols = np.nonzero(mask)
    # 30 cm towel in a 33 cm view: 58.2 of 64 px, centred (the wrist camera's pinhole image of the table
    # plane equals the orthographic camera model)
    edge = (RES - RES * 0.30 / 0.33) / 2
    assert abs(rows.min() - edge) <= 1.0 and abs(cols.min() - edge) <= 1.0
    assert abs((RES - 1 - rows.max()) - edge) <= 1.0 and abs((RES - 1 - cols.max()) - edge) <= 1.0
    assert mask.mean() == pytest.approx((0.30 / 0.33) ** 2, abs=0.03)


def test_the_rendered_flat_towel_is_located_to_under_a_pixel(sim):
    """The goal programs are placed on the towel where the wrist camera sees it: its turn and centre from
    the SAPIEN render's fabric mask (64 px), against the simulated particles."""
    sim.reset(reset_request(ResetMode.FLAT))
    rest = sim.towel.positions()[:, :2]
    for _ in range(4):
        td = sim.reset(reset_request(ResetMode.FLAT_JITTERED))
        angle, shift = rigid_pose(rest, sim.towel.positions()[:, :2])
        pose = locate_flat_towel(td["fabric_mask"].numpy(), sim.camera, sim.towel_size)
        assert pose is not None
        assert abs(math.degrees(pose.angle - angle)) < 0.4, (pose, math.degrees(angle))
        assert np.hypot(pose.x - shift[0], pose.y - shift[1]) < 0.001, (pose, shift)


def test_a_real_fold_moves_the_mask_the_way_the_fold_says(sim):
    """Right half over the left half (13 cm to the left): the right half of the mask goes, the left stays."""
    ideal = make_env("ideal", resolution=RES)
    fold = get_goal("double_straight").for_towel(0.30)[0]
    td = sim.reset(reset_request(ResetMode.FLAT))
    before = td["fabric_mask"].numpy()
    td["action"] = fold_to_action(sim, fold)
    td = sim.step(td)["next"]
    assert FoldStatus(int(td["fold_status"])) is FoldStatus.OK
    after = td["fabric_mask"].numpy()
    half = RES // 2
    assert after[:, : half - 2].mean() > 0.9 * before[:, : half - 2].mean()  # the left half stays covered
    assert after[:, half + 4 :].mean() < 0.15 * before[:, half + 4 :].mean()  # the right half is lifted off
    assert after.sum() == pytest.approx(before.sum() / 2, rel=0.15)
    tdi = ideal.reset(reset_request(ResetMode.FLAT))
    tdi["action"] = fold_to_action(ideal, fold)
    expected = ideal.step(tdi)["next"]["fabric_mask"].numpy()
    iou = (after & expected).sum() / (after | expected).sum()
    assert iou > 0.8
    # the folded half lies on top: the towel is two layers thick over the left half
    z = sim.towel.positions()[:, 2]
    assert z.max() > 0.003


def test_a_two_layer_flap_follows_the_fingers_without_stretching(sim):
    """The double triangle's second fold carries a two-layer flap 33 cm, pinched near its tip. With
    3.33 ms substeps and 4 VBD iterations the edges there stretch to 1.8x behind the fingers and the
    flap springs back short after the release; the default 1.67 ms x 3 keeps them within 1.2x. A new
    grasp starts the peak afresh. Both picks lie on the fabric, so neither snaps."""
    snapped = sim.events["snapped_picks"]
    result = run_program(sim, "double_triangle")
    assert result.statuses == [FoldStatus.OK, FoldStatus.OK]
    assert sim.events["snapped_picks"] == snapped
    peak = sim.towel.carry_stretch
    assert 1.0 < peak < 1.4
    assert peak >= sim.towel.edge_stretch()  # at rest now, the peak was while carried
    for x, y in [(-0.09, 0.0), (-0.12, 0.05), (-0.12, -0.05)]:  # inside the small triangle it makes
        assert layers_at(sim.towel, x, y) == 4, (x, y)
    sim.towel.grasp(sim.towel.positions()[0], 0.016)
    try:
        assert sim.towel.carry_stretch == 1.0
    finally:
        sim.towel.release()


def test_colour_mask_agrees_with_sapien_segmentation(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    td = fold_at(sim, td, 0.14, -0.14, 0.75 * math.pi, 0.2)
    mask = td["fabric_mask"].numpy()
    seg = sim.scene.towel_segmentation()
    assert seg.any()
    assert (mask & seg).sum() / (mask | seg).sum() > 0.97


def test_off_fabric_pick_snaps_to_the_nearest_fabric_pixel(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    before = td["fabric_mask"].numpy()
    snapped = sim.events["snapped_picks"]
    td["action"] = fold_action(RES / 2, RES - 1, math.pi, 0.10)  # right of the towel's right edge
    td = sim.step(td)["next"]
    assert sim.events["snapped_picks"] == snapped + 1
    assert FoldStatus(int(td["fold_status"])) is FoldStatus.OK
    assert td["fabric_mask"].numpy().sum() < 0.9 * before.sum()


def test_place_off_the_table_is_refused_and_nothing_moves(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    q = sim.towel.positions()
    td = fold_at(sim, td, 0.1, 0.0, 0.0, 0.45)
    assert FoldStatus(int(td["fold_status"])) is FoldStatus.OUT_OF_WORKSPACE
    np.testing.assert_allclose(sim.towel.positions(), q, atol=1e-6)


def test_unreachable_grasp_is_reported_not_raised(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    q = sim.towel.positions()
    original = sim.scene.solve_ik
    sim.scene.solve_ik = lambda pose, seed, tol=2e-3: None if pose.p[2] < 0.05 else original(pose, seed, tol)
    try:
        td = fold_at(sim, td, 0.1, 0.0, math.pi, 0.1)
    finally:
        sim.scene.solve_ik = original
    assert FoldStatus(int(td["fold_status"])) is FoldStatus.UNREACHABLE
    np.testing.assert_allclose(sim.towel.positions(), q, atol=1e-6)


def test_held_cloth_is_stepped_with_the_held_schedule_and_free_cloth_with_the_free_one():
    """Frames while the fingers hold the towel run the small substeps (``substeps_per_frame``,
    ``iterations``); frames with nothing held run ``free_substeps_per_frame`` x ``free_iterations``.
    Three towels: the defaults, one with other free settings (those of held frames) and one with other
    held settings, all given the same lift of a corner and drop. The CPU solve is deterministic, so
    the same schedule gives the same positions to the bit."""
    towels = {
        "default": NewtonTowel(),
        "other_free": NewtonTowel(ClothConfig(free_substeps_per_frame=20, free_iterations=3)),
        "other_held": NewtonTowel(ClothConfig(iterations=4)),
    }
    held, dropped = {}, {}
    for name, towel in towels.items():
        towel.reset_flat()
        corner = towel.positions()[0].copy()
        assert towel.grasp(corner, 0.005) == 1
        for i in range(1, 7):
            towel.frame(corner + [0.02 * i, 0.0, 0.015 * i])
        held[name] = towel.positions()
        towel.release()
        for _ in range(4):
            towel.frame()
        dropped[name] = towel.positions()
    assert np.array_equal(held["default"], held["other_free"])
    assert not np.array_equal(held["default"], held["other_held"])
    assert not np.array_equal(dropped["default"], dropped["other_free"])
    assert np.abs(held["default"] - towels["default"].rest).max() > 0.05  # the corner did rise
    for q in dropped.values():  # every schedule lets the corner fall back towards the table
        assert q[0, 2] < held["default"][0, 2] - 0.02


def test_a_diagonal_fold_lays_the_flap_on_top():
    """VBD's DAT truncation keeps the layers apart: a corner carried over the diagonal to the opposite
    corner ends with every particle of the flap above the lower layer's particle beneath it."""
    towel = NewtonTowel(ClothConfig())
    towel.reset_flat()
    rest = towel.rest[:, :2]
    start = int(np.argmin(rest.sum(axis=1)))  # the corner at (-x, -y)
    corner = towel.positions()[start].copy()
    assert towel.grasp(corner, 0.005) == 1
    end = np.array([-corner[0], -corner[1], 0.012])
    frames = 45
    for i in range(1, frames + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * i / frames)
        point = corner + (end - corner) * s
        point[2] += 0.12 * math.sin(math.pi * s)
        towel.frame(point)
    towel.release()
    towel.settle()
    q = towel.positions()
    cell = towel.config.size / (towel.config.particles_per_side - 1)
    flap = rest.sum(axis=1) < -cell  # the half that was carried over (the crease's row excluded)
    lower = rest.sum(axis=1) > cell
    assert np.isfinite(q).all() and towel.health(box_half=0.35).ok
    beneath = np.argmin(np.linalg.norm(q[flap, None, :2] - q[None, lower, :2], axis=2), axis=1)
    # the flap's particles land near their mirror images across the crease (x + y = 0), above the lower half
    assert np.median(np.linalg.norm(q[flap, :2] + rest[flap, ::-1], axis=1)) < 0.03
    assert (q[flap, 2] > q[lower][beneath, 2]).all()


def test_the_fingers_pinch_the_layers_under_them_not_only_a_raised_particle_beside(sim):
    """Two layers (the towel's right half folded over the left), one particle of the upper layer raised
    1.5 cm beside the pick, as a flap corner that stands up: the fingers close on the surface at the pick
    and take both layers under them, that particle included. A layer more than 6 mm under that surface
    (the lower one, with the upper lifted 1 cm) is not taken."""
    sim.reset(reset_request(ResetMode.FLAT))
    towel = sim.towel
    q = towel.positions()
    right = q[:, 0] > 1e-6
    q[right, 0] *= -1.0  # mirrored onto the left half
    q[right, 2] = 0.0045  # the upper layer
    pick = np.array([-0.075, 0.135, 0.0045])
    near = np.flatnonzero(np.linalg.norm(q[:, :2] - pick[:2], axis=1) <= 0.016)
    assert right[near].any() and (~right[near]).any()  # both layers lie under the fingers
    raised = near[right[near]][0]
    q[raised, 2] = 0.015
    towel.set_positions(q)
    try:
        held = set(towel.grasp(pick, 0.016) and towel.grasped.tolist())
        assert held == set(near.tolist())
        towel.release()
        q[right, 2] = 0.012  # the upper layer 1 cm over the lower one, the fingers on it
        towel.set_positions(q)
        held = set(towel.grasp(pick + [0.0, 0.0, 0.0075], 0.016) and towel.grasped.tolist())
        assert held == set(near[right[near]].tolist())
    finally:
        towel.release()


def test_the_small_inward_goal_is_told_apart_from_the_flat_start(sim):
    """The robot's small inward fold leaves a corner flap of ~6 cm legs: under 3% of the towel's image, so
    the flat start passed as that goal while the threshold was a fraction of the goal alone (60 jittered
    starts: 0.015-0.031, 59 of them passed).
    Now the disagreeing area counts too: the start is no goal, the program run again from it is."""
    goal = make_goal(sim, "small_inward")
    start = sim.reset(reset_request(ResetMode.FLAT_JITTERED, goal.pixels))
    assert sim.goal.area_m2 * float(start["goal_mismatch"]) > sim.success_measure.max_mismatch_area_m2
    assert not start["success"].item()
    again = run_program(sim, "small_inward", reset=ResetMode.FLAT_JITTERED, goal_pixels=goal.pixels)
    assert again.final["success"].item(), float(again.final["goal_mismatch"])


def test_non_finite_cloth_is_flagged_and_the_env_recovers(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    q = sim.towel.positions()
    q[5, 2] = np.nan
    sim.towel.set_positions(q)
    unstable = sim.events["sim_unstable"]
    td = fold_at(sim, td, 0.1, 0.0, math.pi, 0.1)
    assert FoldStatus(int(td["fold_status"])) is FoldStatus.SIM_UNSTABLE
    assert sim.events["sim_unstable"] == unstable + 1
    assert np.isfinite(sim.towel.positions()).all()
    assert td["fabric_mask"].numpy().mean() == pytest.approx((0.30 / 0.33) ** 2, abs=0.04)  # flat again


def test_state_round_trip_reproduces_the_picture(sim):
    td = sim.reset(reset_request(ResetMode.FLAT))
    td = fold_at(sim, td, -0.12, 0.12, -math.pi / 4, 0.12)
    saved, pixels = sim.get_state(), td["pixels"].numpy()
    fold_at(sim, td, 0.12, 0.0, math.pi, 0.1)
    sim.set_state(saved)
    again = sim.reset(reset_request(ResetMode.KEEP))["pixels"].numpy()
    assert np.abs(again.astype(int) - pixels.astype(int)).max() <= 2
    # a state saved under other cloth settings is refused, naming them: here one saved with 3.33 ms x 4
    old = copy.deepcopy(saved)
    old["fabric"]["towel"]["config"].update(substep=1 / 300, substeps_per_frame=10, iterations=4)
    old["fabric"]["towel"]["q"] = old["fabric"]["towel"]["q"] + [0.05, 0.0, 0.0]
    with pytest.raises(ValueError, match="other cloth settings") as refused:
        sim.set_state(old)
    message = str(refused.value)
    assert "substep 0.00333" in message and "(this env: 0.00166" in message
    assert "ClothConfig.from_dict(state['fabric']['towel']['config'])" in message
    # one saved by a version without a setting is refused by name, not completed with a guess
    del old["fabric"]["towel"]["config"]["free_iterations"]
    with pytest.raises(ValueError, match=r"missing keys \['free_iterations'\]"):
        sim.set_state(old)
    assert np.abs(sim.towel.positions() - saved["fabric"]["towel"]["q"]).max() < 1e-6  # nothing was restored


def test_a_saved_cloth_config_is_read_back_exactly_and_other_versions_are_refused_by_key():
    current = ClothConfig(iterations=4, free_iterations=2)
    assert ClothConfig.from_dict(asdict(current)) == current
    with pytest.raises(ValueError, match=r"unknown keys \['stiffness'\], missing keys \[\]"):
        ClothConfig.from_dict({**asdict(current), "stiffness": 1.0})
    older = {k: v for k, v in asdict(current).items() if not k.startswith("free_")}
    with pytest.raises(ValueError, match=r"missing keys \['free_iterations'"):
        ClothConfig.from_dict(older)


def test_soft_reset_drops_the_towel_somewhere_new(sim):
    flat = sim.reset(reset_request(ResetMode.FLAT))["fabric_mask"].numpy()
    first = sim.reset(reset_request(ResetMode.SOFT))["fabric_mask"].numpy()
    second = sim.reset(reset_request(ResetMode.SOFT))["fabric_mask"].numpy()
    q = sim.towel.positions()
    assert np.isfinite(q).all() and np.abs(q[:, :2]).max() < 0.3
    assert 0.1 < first.mean() < flat.mean() - 0.05  # crumpled, partly folded onto itself
    assert (first ^ second).mean() > 0.02  # the landing differs between drops


@pytest.mark.parametrize("setting", [{"move_time": 0.0}, {"lift_ratio": 2.0}, {"grasp_radius": 0.2}])
def test_bad_motion_settings_are_refused_by_name(setting):
    (name, value), = setting.items()
    with pytest.raises(ValueError, match=f"{name} must be .*{value!r}"):
        make_env("sapien", resolution=RES, **setting)


@pytest.mark.parametrize(
    "setting",
    [
        {"particles_per_side": 12},
        {"substeps_per_frame": 7},
        {"free_substeps_per_frame": 5},
        {"free_iterations": 0},
        {"substep": 0.0},
        {"self_contact_detection": "never"},
    ],
)
def test_bad_cloth_settings_are_refused_by_name(setting):
    (name, value), = setting.items()
    with pytest.raises(ValueError, match=f"{name} must .*{value!r}"):
        ClothConfig(**setting)


def test_two_evaluation_workers_fold_each_trial_as_one_process_does():
    """Whole trials on two spawned workers, each with its own simulator, give the IoU after every
    fold bit for bit as one process running them in order: a trial depends on its seed alone."""
    from foldrl.agent.action_grid import TRAIN_GRID
    from foldrl.evaluation.comparison import baseline_policies, eval_env, evaluate_methods
    from foldrl.settings import CENTRE_BIAS, EnvConfig, EvalConfig

    env_cfg = EnvConfig(backend="sapien", resolution=RES)
    policies = baseline_policies(TRAIN_GRID, CENTRE_BIAS, ("random", "grid_oracle"))
    curves = {}
    for workers in (1, 2):
        cfg = EvalConfig(trials=2, max_folds=1, goals=("small_inward",), baselines=(), progress=False, workers=workers)
        env = eval_env(env_cfg, cfg)
        try:
            res = evaluate_methods(env, policies, cfg, env_cfg=env_cfg)
        finally:
            env.close()
        curves[workers] = {m: [ev.iou for ev in r.values()] for m, r in res.items()}
    assert curves[2] == curves[1]
    assert curves[1]["random"][0][0] != curves[1]["random"][0][1]  # the two trials fold differently


def test_two_collection_workers_collect_the_dataset_one_does(tmp_path):
    """Physical random collection in episodes seeded one by one: two spawned workers, each with its
    own simulator, write the dataset one process writes, byte for byte. The soft reset drops the
    towel from the flat, so an episode does not depend on the one before."""
    from foldrl.config import parse_config
    from foldrl.data.collection import collect
    from foldrl.data.dataset import FoldDataset
    from foldrl.settings import CollectConfig

    data = {}
    for workers in (1, 2):
        cfg = parse_config(CollectConfig(), [f"--out={tmp_path / str(workers)}", "--env.backend=sapien",
                                             f"--env.resolution={RES}", "--size=4", "--soft_reset_every=2",
                                             f"--workers={workers}", "--progress=false", "--sheet_transitions=0"])
        assert collect(cfg).complete
        data[workers] = FoldDataset.open(tmp_path / str(workers)).storage[:4]
    for key in ("pixels", "action", ("next", "pixels"), ("next", "fold_status"), "checksum"):
        assert torch.equal(data[2][key], data[1][key]), key
    assert not torch.equal(data[1]["pixels"][0], data[1]["pixels"][2])  # the two episodes' soft resets differ
