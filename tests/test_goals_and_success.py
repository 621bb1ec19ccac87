import math

import cv2
import numpy as np
import pytest
import torch
from helpers import RES, rigid_pose
from tensordict import TensorDict

from envs import FoldStatus, ResetMode, SuccessMeasure, make_env, reset_request
from envs.appearance import locate_flat_towel
from envs.goals import (
    EDGE_INSET,
    GOALS,
    PAPER_GOALS,
    TEST_TIME_GOALS,
    Fold,
    FoldProgram,
    GoalProgramFailed,
    double_triangle,
    get_goal,
    make_goal,
    run_program,
    save_goal_sheet,
)
from foldrl.evaluation.success_calibration import calibrate_success


def test_library_has_the_paper_goals_and_test_time_goals():
    assert PAPER_GOALS == ("small_inward", "double_inward", "four_corners_inward", "triangle", "double_straight", "double_triangle")
    assert TEST_TIME_GOALS == ("edge_22deg", "edge_19cm", "four_corners_centre")
    train_angles = {round(i * math.pi / 4, 6) for i in range(8)}
    train_distances = {0.065, 0.13, 0.26}
    for name in PAPER_GOALS:  # edge picks, each with a same-crease fold in the training bins
        for f in GOALS[name].folds:
            assert round(f.angle % (2 * math.pi), 6) in train_angles, (name, f)
            assert f.distance >= 0.065, (name, f)
    needs = [(round(f.angle % (2 * math.pi), 6) in train_angles, round(f.distance, 6) in train_distances) for n in TEST_TIME_GOALS for f in GOALS[n].folds]
    assert (False, True) in needs and (True, False) in needs  # one needs a new angle, one a new distance
    # four corners inward folds every corner with b)'s 13 cm bin; the tips meet at the centre only on 19.5 cm
    assert [f.distance for f in GOALS["four_corners_inward"].folds] == [0.13] * 4
    assert GOALS["four_corners_inward"].folds[:2] == GOALS["double_inward"].folds
    assert [round(f.distance, 6) for f in GOALS["four_corners_centre"].folds] == [0.195] * 4
    for f in GOALS["four_corners_centre"].folds:  # crease 3 mm outside the quarter diagonal: the tip lands 6 mm short of the centre
        crease = math.hypot(*f.pick) - f.distance / 2
        assert 2 * crease - 0.15 * math.sqrt(2) == pytest.approx(0.006, abs=1e-6)
    with pytest.raises(ValueError, match="unknown goal 'spiral'"):
        get_goal("spiral")


@pytest.mark.parametrize("name", PAPER_GOALS)
def test_paper_goals_are_reachable_with_training_bins_on_the_analytic_model(env, name):
    """The interior-pick fold with the largest training distance and the same crease gives the same state."""
    program = GOALS[name]
    binned = FoldProgram(name, program.title, tuple(
        f.with_distance(max(d for d in (0.065, 0.13, 0.26) if d <= f.distance + 1e-9)) for f in program.folds
    ))
    assert all(round(f.distance, 6) in (0.065, 0.13, 0.26) for f in binned.folds)
    goal = run_program(env, program).fabric_mask
    got = run_program(env, binned).fabric_mask
    assert (goal ^ got).mean() < 0.005


@pytest.mark.parametrize("name", list(GOALS))
def test_program_reproduces_its_goal(env, name):
    goal = run_program(env, name)
    assert all(s.name == "OK" for s in goal.statuses)
    again = run_program(env, name, goal_pixels=goal.pixels)
    np.testing.assert_array_equal(again.pixels, goal.pixels)  # deterministic from the exact flat start
    assert again.final["success"].item() and again.final["goal_mismatch"].item() == 0.0
    # the goal state restores exactly
    env.set_state(goal.state)
    td = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.KEEP))}, []))
    np.testing.assert_array_equal(td["pixels"].numpy(), goal.pixels)


@pytest.mark.parametrize("name, layers", [("double_straight", 4), ("double_triangle", 4), ("triangle", 2)])
def test_layered_goals_have_stacked_layers(env, name, layers):
    run_program(env, name)
    assert env.layer_count().max() == layers


def test_success_measure_calibration_on_the_analytic_env():
    """The calibrated default: own programs succeed in >= 95% from the standard start, the random policy rarely."""
    env = make_env("ideal", resolution=RES, seed=0)
    report = calibrate_success(env, trials=20, random_folds=5, progress=False)
    print("\n" + report.markdown())
    measure = env.success_measure
    for g in report.goals:
        assert g.program_successes >= 19, (g.goal, g.program_mismatch)
        assert g.threshold == min(measure.max_mismatch, measure.max_mismatch_area_m2 / g.goal_area_m2), g
        assert g.start_mismatch > g.threshold, g.goal  # an untouched towel is not the goal
        assert g.other_goals_min > g.threshold, g.goal  # goals are told apart
        assert g.separates, g
    random_rate = sum(g.random_successes for g in report.goals) / (len(report.goals) * report.trials)
    assert random_rate <= 0.10
    assert report.worst_program_p95 < measure.max_mismatch < report.separation
    assert report.worst_program_p95_area_m2 < measure.max_mismatch_area_m2 < report.separation_area_m2


def test_registration_absorbs_small_rigid_offsets_only(env):
    goal = run_program(env, "triangle")
    measure = env.success_measure
    template = measure.prepare(goal.pixels, None, env.camera)
    h, w = goal.fabric_mask.shape
    px = env.camera.pixel_size

    def moved(deg, dx_m):
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), deg, 1.0)
        m[0, 2] += dx_m / px
        img = cv2.warpAffine(goal.pixels, m, (w, h), flags=cv2.INTER_NEAREST, borderValue=tuple(int(v) for v in goal.pixels[0, 0]))
        return img, env.fabric_colour.mask(img)

    img, mask = moved(3.0, 0.01)
    near = measure.score(img, mask, template, env.camera)
    assert near.success and near.iou < 0.95  # raw IoU drops, the registered mismatch does not
    img, mask = moved(25.0, 0.0)
    assert not measure.score(img, mask, template, env.camera).success
    flat = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.FLAT))}, []))
    assert not measure.score(flat["pixels"].numpy(), flat["fabric_mask"].numpy(), template, env.camera).success


def test_a_large_goal_tolerates_a_disagreeing_area_not_a_fraction_of_itself(env):
    """On a goal the size of the flat towel, 3% is 27 cm^2: a missing corner of 16 cm^2 (the physical small
    inward fold's flap) stays under it, and must still count as a different state. A corner of 6 cm^2 is
    within the executions' spread and passes; on a quarter-size goal the fraction decides."""
    measure = env.success_measure
    flat = env.reset(reset_request(ResetMode.FLAT))
    goal = flat["pixels"].numpy()
    template = measure.prepare(goal, None, env.camera)
    assert 0.085 < template.area_m2 < 0.1  # the 30 cm towel, to the pixel edges at 64 px
    assert measure.threshold(template) == pytest.approx(measure.max_mismatch_area_m2 / template.area_m2)
    assert measure.threshold(template) < measure.max_mismatch
    px = env.camera.pixel_size
    rows, cols = np.nonzero(flat["fabric_mask"].numpy())
    r, c = np.mgrid[: goal.shape[0], : goal.shape[1]]
    from_corner = (rows.max() - r) + (cols.max() - c)  # pixels: L1 distance from the bottom-right corner

    def without_corner(legs_m):
        img = goal.copy()
        img[from_corner < legs_m / px] = goal[0, 0]  # table colour
        return img, env.fabric_colour.mask(img)

    img, mask = without_corner(0.057)  # legs 5.7 cm: 16 cm^2
    score = measure.score(img, mask, template, env.camera)
    assert score.mismatch < measure.max_mismatch  # under the fraction: only the area tells it apart
    assert score.mismatch * template.area_m2 > measure.max_mismatch_area_m2 and not score.success, score
    img, mask = without_corner(0.035)  # legs 3.5 cm: 6 cm^2
    score = measure.score(img, mask, template, env.camera)
    assert score.mismatch > 0 and score.success, score
    quarter = measure.prepare(run_program(env, "double_straight").pixels, None, env.camera)
    assert quarter.area_m2 < 0.3 * template.area_m2 and measure.threshold(quarter) == measure.max_mismatch


def test_success_measure_rejects_bad_settings():
    with pytest.raises(ValueError, match="max_mismatch"):
        SuccessMeasure(max_mismatch=-0.1)
    with pytest.raises(ValueError, match="max_mismatch_area_m2"):
        SuccessMeasure(max_mismatch_area_m2=float("nan"))
    with pytest.raises(ValueError, match="rotation_step_deg"):
        SuccessMeasure(rotation_step_deg=0)


def test_goal_sheet_is_written(env, tmp_path):
    results, sheet = save_goal_sheet(env, tmp_path / "goals.png")
    img = cv2.imread(str(tmp_path / "goals.png"))
    assert img is not None and img.shape[:2] == sheet.shape[:2]
    assert set(results) == set(GOALS)


def test_a_goal_is_made_only_from_a_program_run_whose_folds_all_came_out_ok():
    env = make_env("ideal", resolution=RES, seed=0)
    good = make_goal(env, "triangle")
    assert good.statuses == [FoldStatus.OK] and good.pixels.shape == (RES, RES, 3)
    # a fold that picks off the towel is a NO_OP on the analytic env: that run is no goal of the program
    off = FoldProgram("off_towel", "off towel", (Fold((0.16, 0.16), math.pi, 0.13),))
    assert run_program(env, off).statuses == [FoldStatus.NO_OP]
    with pytest.raises(GoalProgramFailed, match=r"goal 'off_towel'.*in 2 attempts.*\[\['NO_OP'\], \['NO_OP'\]\]"):
        make_goal(env, off, attempts=2)
    # the recipes report it as a one-line error, as they do bad settings
    with pytest.raises(ValueError, match="off_towel"):
        make_goal(env, off, attempts=1)


def test_a_goal_at_the_edge_of_the_view_counts_only_what_is_shown(env):
    """Registration moves the current image; goal fabric where it brings in the unseen part of the scene
    is not shown, so it disagrees, but a strip thinner than the measure's opening (1.2 cm) drops out.
    The double triangle lies along the towel's left edge, 1 cm inside the view: the same fold 1.5 cm
    further left (part of it out of view) is that goal; 2.6 cm further left, a fifth of it out of view,
    it no longer shows the goal's layered left edge; a wrong fold there is no goal either."""
    goal = run_program(env, "double_triangle")
    measure = env.success_measure
    template = measure.prepare(goal.pixels, None, env.camera)
    px = env.camera.pixel_size
    cols = np.nonzero(goal.fabric_mask.any(axis=0))[0]
    assert cols.min() * px < 0.02  # the goal reaches within 2 cm of the view's left border
    table = goal.pixels[0, 0]

    def shifted_left(pixels, metres):
        shift = int(round(metres / px))
        img = np.empty_like(pixels)
        img[:, :-shift] = pixels[:, shift:]
        img[:, -shift:] = table
        return img, env.fabric_colour.mask(img)

    img, mask = shifted_left(goal.pixels, 0.015)
    assert mask.sum() < 0.95 * goal.fabric_mask.sum()  # some of the fabric left the view
    score = measure.score(img, mask, template, env.camera)
    assert score.success and score.mismatch == 0.0, score
    img, mask = shifted_left(goal.pixels, 0.026)
    assert mask.sum() < 0.85 * goal.fabric_mask.sum()
    score = measure.score(img, mask, template, env.camera)
    assert not score.success and score.mismatch > 3 * measure.max_mismatch, score
    wrong = run_program(env, "double_straight")
    img, mask = shifted_left(wrong.pixels, 0.015)
    assert not measure.score(img, mask, template, env.camera).success


def test_a_flat_towel_is_located_to_under_a_pixel(env):
    """From the fabric mask alone (64 px: 5.2 mm a pixel), the jittered flat towel's turn and centre."""
    env.reset(reset_request(ResetMode.FLAT))
    flat = env.get_state()["fabric"]["xy"]
    errors = []
    for _ in range(12):
        td = env.reset(reset_request(ResetMode.FLAT_JITTERED))
        angle, shift = rigid_pose(flat, env.get_state()["fabric"]["xy"])
        pose = locate_flat_towel(td["fabric_mask"].numpy(), env.camera, env.towel_size)
        assert pose is not None and pose.misfit < 0.02
        errors.append((abs(math.degrees(pose.angle - angle)), abs(pose.x - shift[0]), abs(pose.y - shift[1])))
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.5 and errors[:, 1:].max() < 0.0015, errors
    # a folded or crumpled towel is no flat square: nothing to place a program on
    folded = run_program(env, "triangle")
    assert locate_flat_towel(folded.fabric_mask, env.camera, env.towel_size) is None
    crumpled = env.reset(reset_request(ResetMode.SOFT))["fabric_mask"].numpy()
    assert locate_flat_towel(crumpled, env.camera, env.towel_size) is None
    assert locate_flat_towel(np.zeros_like(crumpled), env.camera, env.towel_size) is None


def test_programs_are_placed_on_the_towel_where_it_lies():
    """With twice the default jitter (4 deg, 8 mm) the programs in fixed workspace coordinates miss the
    corners they are written for; placed on the located towel they make their goals."""
    env = make_env("ideal", resolution=RES, seed=0, flat_jitter_deg=4.0, flat_jitter_m=0.008)
    for name in ("four_corners_centre", "double_triangle"):
        goal = make_goal(env, name)
        assert goal.towel_pose is not None and abs(goal.towel_pose.angle) < 1e-6  # the exact flat start
        runs = {
            locate: [run_program(env, name, reset=ResetMode.FLAT_JITTERED, goal_pixels=goal.pixels, locate=locate)
                     for _ in range(10)]
            for locate in (False, True)
        }
        fixed = sum(bool(r.final["success"]) for r in runs[False])
        placed = sum(bool(r.final["success"]) for r in runs[True])
        assert placed == 10 and fixed <= 6, (name, fixed, placed)
        for r in runs[True]:  # the first pick follows the towel's corner
            c, s = math.cos(r.towel_pose.angle), math.sin(r.towel_pose.angle)
            x, y = GOALS[name].folds[0].pick
            row, col = env.camera.world_to_pixel(r.towel_pose.x + c * x - s * y, r.towel_pose.y + s * x + c * y)
            assert r.actions[0][:2].tolist() == pytest.approx([float(row), float(col)], abs=1e-4)
    with pytest.raises(ValueError, match=r"goal 'triangle'.*reset SOFT.*no flat 0.3 m square towel.*locate=False"):
        run_program(env, "triangle", reset=ResetMode.SOFT)
    assert len(run_program(env, "triangle", reset=ResetMode.SOFT, locate=False).statuses) == 1


def test_double_triangle_second_pick_moves_along_its_crease(env):
    """The double triangle's second pick may sit anywhere inside the triangle's tip: the crease (the
    bisector of pick and place) stays the triangle's symmetry axis, so the analytic env folds the same
    goal. The goal library holds the default; a pick outside the triangle is refused by name."""
    assert double_triangle() == GOALS["double_triangle"]
    half_diagonal = 0.15 * math.sqrt(2)
    tip = double_triangle(EDGE_INSET, 0.0).folds[1]  # at the tip, on the first crease
    r = (half_diagonal - EDGE_INSET) / math.sqrt(2)
    assert tip.pick == pytest.approx((r, r)) and tip.distance == pytest.approx(2 * (half_diagonal - EDGE_INSET))
    goal = run_program(env, "double_triangle").pixels
    for along, across in [(EDGE_INSET, 0.0), (0.03, 0.01), (0.06, 0.03)]:
        fold = double_triangle(along, across).folds[1]
        mid = np.add(fold.pick, np.multiply(fold.distance / 2, (math.cos(fold.angle), math.sin(fold.angle))))
        assert mid.sum() == pytest.approx(0.0, abs=1e-12)  # the crease: the line x = -y, across the fold
        np.testing.assert_array_equal(run_program(env, double_triangle(along, across)).pixels, goal)
    with pytest.raises(ValueError, match="second_pick_across must be in .* got 0.03"):
        double_triangle(0.03, 0.03)
    with pytest.raises(ValueError, match="second_pick_along must be in .* got nan"):
        double_triangle(float("nan"))
