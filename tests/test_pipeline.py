import functools
import json
import math
import os
import re
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import cv2
import imageio.v2 as imageio
import pytest
import torch

from envs import ResetMode, make_env, reset_request
from envs.goals import PAPER_GOALS, Fold, get_goal
from envs.newton_cloth import ClothConfig
from foldrl.agent.action_grid import TEST_GRID, TRAIN_GRID, ActionGrid, GridGeometry
from foldrl.evaluation.comparison import baseline_policies, check_eval, eval_env, evaluate_methods
from foldrl.evaluation.protocol import OracleProgramPolicy, evaluate_policies, evaluate_policy, results_table, snap_fold
from foldrl.settings import CENTRE_BIAS, EnvConfig, EvalConfig

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, WANDB_MODE="disabled", PYTHONUNBUFFERED="1")
QUIET = ["--collect.progress=false", "--train.progress=false", "--eval.progress=false"]


def _run(args, timeout=600):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)


def test_oracle_reaches_every_goal_under_the_protocol():
    env = make_env("ideal", resolution=64, seed=0)
    res = evaluate_policy(env, lambda goal, env: OracleProgramPolicy(env, goal), trials=10, progress=False)
    table = results_table({"oracle": res})
    print("\n" + table)
    for goal, ev in res.items():
        assert ev.success_count >= 9, (goal, ev.successes)
        assert ev.iou[0][-1] > ev.iou[0][0] or ev.iou[0][0] > 0.9


def test_the_grid_oracle_acts_on_its_grid_and_reaches_what_the_grid_can_make():
    """The grid oracle's every action is a bin and canvas pixel of its grid (what a learned policy there
    can choose); the 8x3 training bins make the paper goals, and the 22.5 deg edge needs the 16x5 grid."""
    env = make_env("ideal", resolution=64, seed=0)
    goals = ["small_inward", "four_corners_inward", "double_straight", "edge_22deg"]
    for grid in (TRAIN_GRID, TEST_GRID):
        geometry = GridGeometry(grid, 64)
        policy = OracleProgramPolicy(env, "four_corners_inward", grid)
        td = policy(env.reset(reset_request(ResetMode.FLAT_JITTERED)))
        assert len(policy.actions) == 4
        for action in policy.actions:
            rot, scale, row, col, inside = geometry.bins_of(action[None])  # on the grid, or this raises
            assert bool(inside) and float(grid.distances[int(scale)]) == pytest.approx(0.13, abs=1e-6)
            torch.testing.assert_close(geometry.action_of(rot, scale, row, col)[0], action)
        assert torch.equal(td["action"], policy.actions[0])
    counts = {
        name: {g: ev.success_count for g, ev in evaluate_policy(
            env, lambda goal, env, grid=grid: OracleProgramPolicy(env, goal, grid), goals=goals, trials=5, progress=False).items()}
        for name, grid in (("8x3", TRAIN_GRID), ("16x5", TEST_GRID))
    }
    assert counts["8x3"] == {"small_inward": 5, "four_corners_inward": 5, "double_straight": 5, "edge_22deg": 0}, counts
    assert counts["16x5"] == {g: 5 for g in goals}, counts


def _iou_curves(env_cfg, policies, workers, goals, trials=3, max_folds=2):
    cfg = EvalConfig(trials=trials, max_folds=max_folds, goals=goals, baselines=(), progress=False, workers=workers)
    env = eval_env(env_cfg, cfg)
    try:
        return {m: {g: ev.iou for g, ev in res.items()} for m, res in evaluate_methods(env, policies, cfg, env_cfg=env_cfg).items()}
    finally:
        env.close()


def test_each_trial_is_seeded_on_its_own_so_workers_and_other_goals_do_not_change_it():
    """Two worker processes give every trial's IoU curve exactly as one process does, and a goal
    evaluated alone gets the same trials as beside other goals."""
    env_cfg = EnvConfig(backend="ideal", resolution=32)
    policies = baseline_policies(TRAIN_GRID, CENTRE_BIAS, ("random", "grid_oracle"))
    one = _iou_curves(env_cfg, policies, 1, ("small_inward", "triangle"))
    assert _iou_curves(env_cfg, policies, 2, ("small_inward", "triangle")) == one
    alone = _iou_curves(env_cfg, policies, 1, ("triangle",))
    assert alone["random"]["triangle"] == one["random"]["triangle"]
    assert alone["grid_oracle"]["triangle"] == one["grid_oracle"]["triangle"]
    assert len({tuple(curve) for curve in one["random"]["triangle"]}) == 3  # each trial its own start and folds


def test_workers_are_refused_what_they_cannot_run_before_any_trial():
    env_cfg = EnvConfig(backend="ideal", resolution=32)
    with pytest.raises(ValueError, match="the policy 'mine' cannot be sent there"):
        _iou_curves(env_cfg, {"mine": lambda goal, env: OracleProgramPolicy(env, goal)}, 2, ("triangle",))
    with pytest.raises(ValueError, match="--eval.workers=2: the hardware backend has one robot"):
        check_eval(EvalConfig(workers=2), EnvConfig(backend="hardware"))
    with pytest.raises(ValueError, match="--eval.workers must be >= 1, got 0"):
        check_eval(EvalConfig(workers=0))


def test_a_worker_whose_env_fails_stops_the_evaluation_with_its_error():
    env = make_env("ideal", resolution=32, seed=0)
    policies = baseline_policies(TRAIN_GRID, CENTRE_BIAS, ("grid_oracle",))
    with pytest.raises(ValueError, match="unknown env backend 'nowhere'"):
        evaluate_policies(env, policies, goals=["triangle"], trials=2, max_folds=1, progress=False, workers=2,
                          env_factory=functools.partial(make_env, "nowhere"))


def test_snap_fold_rounds_the_angle_then_keeps_the_crease():
    fold = Fold((0.10, 0.0), math.radians(170.0), 0.18)
    snapped = snap_fold(fold, TRAIN_GRID)
    assert snapped.angle == pytest.approx(math.pi) and snapped.distance == pytest.approx(0.13)
    # the crease (the bisector of pick and place) of the 180 deg fold stays where it was: x = 0.10 - 0.09
    assert snapped.pick[0] - snapped.distance / 2 == pytest.approx(0.10 - 0.09) and snapped.pick[1] == pytest.approx(0.0)


def test_the_grid_oracle_takes_no_bin_whose_pick_leaves_the_towel():
    """The triangle's 40 cm fold on a grid with 26 and 52 cm bins: 52 cm is nearer, but with the crease
    kept its pick lies 6 cm past the corner, off the towel (and off a 32 px image), so the grid oracle
    folds at 26 cm; ``snap_fold`` without a predicate still returns the nearest."""
    grid = ActionGrid(rotations=8, scales=(1.0, 0.5, 0.25))
    fold = get_goal("triangle").for_towel(0.30)[0]
    assert snap_fold(fold, grid).distance == pytest.approx(0.52)
    assert snap_fold(fold, grid, lambda f: f.distance < 0.5).distance == pytest.approx(0.26)
    env = make_env("ideal", resolution=32, seed=0)
    td = env.reset(reset_request(ResetMode.FLAT))
    action = OracleProgramPolicy(env, "triangle", grid)(td)["action"]
    assert float(action[3]) == pytest.approx(0.26)
    assert td["fabric_mask"][round(float(action[0])), round(float(action[1]))]


def test_the_oracle_places_its_program_on_the_towel_where_it_lies():
    """With twice the default jitter the programs in fixed workspace coordinates miss their corners
    (``tests/test_goals_and_success.py``); the oracle reads the towel's pose from the first observation."""
    env = make_env("ideal", resolution=64, seed=0, flat_jitter_deg=4.0, flat_jitter_m=0.008)
    goals = ["four_corners_centre", "double_triangle"]
    res = evaluate_policy(env, lambda goal, env: OracleProgramPolicy(env, goal), goals=goals, trials=10, progress=False)
    assert {goal: ev.success_count for goal, ev in res.items()} == {goal: 10 for goal in goals}


def test_tiny_comparison_end_to_end_and_resume(tmp_path):
    out, data = tmp_path / "run", tmp_path / "data"
    args = ["recipes/dqn_scaled.py", "--preset=tiny", "--collect.env.resolution=64", f"--out={out}", f"--collect.out={data}", *QUIET]
    first = _run(args)
    assert first.returncode == 0, first.stdout + first.stderr
    table = (out / "results.md").read_text()
    for column in ("scaled", "scaled 16x5", "noscale", "random", "oracle", "grid_oracle"):
        assert f" {column} |" in table
    assert "| triangle |" in table and "| small_inward |" in table
    assert cv2.imread(str(out / "iou_curves.png")) is not None
    assert cv2.imread(str(out / "heatmap_triangle.png")) is not None
    assert len(imageio.mimread(out / "rollout_triangle.gif")) >= 2
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["metrics"]["train_steps"] == 20 and set(summary["results"]) == {"scaled", "scaled 16x5", "noscale", "random", "oracle", "grid_oracle"}
    assert (out / "train_noscale" / "checkpoint.pt").exists()  # the ablation, trained on the same dataset
    losses = (out / "train" / "losses.csv").read_text()
    # the same command again: dataset complete, training done -> nothing is recollected or retrained
    again = _run(args)
    assert again.returncode == 0, again.stderr
    assert (out / "train" / "losses.csv").read_text() == losses
    assert json.loads((out / "metrics.json").read_text())["metrics"]["train_steps"] == 20
    # evaluate the checkpoint on another grid; the no-scale ablation refuses untrained distances
    ev = _run(["recipes/evaluate.py", f"--checkpoint={out / 'train' / 'checkpoint.pt'}", "--env.resolution=64",
               "--grid.rotations=16", "--eval.trials=1", "--eval.max_folds=1", "--eval.goals=triangle",
               "--eval.baselines=", f"--out={tmp_path / 'ev'}", "--eval.progress=false"])
    assert ev.returncode == 0, ev.stderr
    assert "scaled 16x3" in (tmp_path / "ev" / "results.md").read_text()
    # the model card's command: both nets, the 16x5 grid on the test-time goals, every baseline, one table
    card = _run(["recipes/evaluate.py", f"--checkpoint={out / 'train' / 'checkpoint.pt'}",
                 f"--ablation_checkpoint={out / 'train_noscale' / 'checkpoint.pt'}", "--eval.goals=triangle",
                 "--test_goals=edge_22deg", "--eval.trials=1", "--eval.max_folds=1",
                 f"--out={tmp_path / 'card'}", "--eval.progress=false"])
    assert card.returncode == 0, card.stderr
    table = (tmp_path / "card" / "results.md").read_text()
    assert "| goal | scaled 8x3 | noscale 8x3 | random | oracle | grid_oracle | scaled 16x5 |" in table
    assert re.search(r"\| triangle \| [01]/1 \| [01]/1 \| [01]/1 \| [01]/1 \| [01]/1 \| n/a \|", table), table
    assert re.search(r"\| edge_22deg \| [01]/1 \| n/a \| n/a \| n/a \| n/a \| [01]/1 \|", table), table


def test_noscale_comparison_and_its_grid_limit(tmp_path):
    out, data = tmp_path / "run", tmp_path / "data"
    res = _run(["recipes/dqn_noscale.py", "--preset=tiny", "--collect.env.resolution=64", f"--out={out}", f"--collect.out={data}",
                "--eval.baselines=", "--ablation=false", *QUIET])
    assert res.returncode == 0, res.stdout + res.stderr
    assert " noscale |" in (out / "results.md").read_text() and "16x5" not in (out / "results.md").read_text()
    bad = _run(["recipes/evaluate.py", f"--checkpoint={out / 'train' / 'checkpoint.pt'}", "--env.resolution=64",
                "--grid.scales=2,1.5,1,0.667,0.5", "--eval.trials=1"])
    assert bad.returncode == 2 and "cannot be evaluated at" in bad.stderr


def test_evaluate_acts_on_the_nets_own_grid_unless_told(tmp_path):
    """A net trained on other bins than the paper's is evaluated on them by default (it was on the 8 x 3
    grid whatever it trained on), and a flag replaces only the setting it names."""
    data, train = tmp_path / "data", tmp_path / "train"
    res = _run(["recipes/collect.py", "--preset=tiny", "--size=12", "--grid.rotations=4", "--grid.scales=1,0.5",
                f"--out={data}", "--progress=false", "--sheet_transitions=0"])
    assert res.returncode == 0, res.stderr
    res = _run(["recipes/train.py", f"--dataset={data}", "--steps=2", f"--out={train}", "--progress=false", "--logger="])
    assert res.returncode == 0, res.stderr
    common = [f"--checkpoint={train / 'checkpoint.pt'}", "--eval.trials=1", "--eval.max_folds=1", "--eval.goals=triangle",
              "--eval.baselines=grid_oracle", "--eval.progress=false"]
    for flags, bins in [([], "4x2"), (["--grid.scales=1,0.5,0.25"], "4x3")]:
        out = tmp_path / f"ev_{bins}"
        res = _run(["recipes/evaluate.py", *common, *flags, f"--out={out}"])
        assert res.returncode == 0, res.stderr
        assert f"| goal | scaled {bins} | grid_oracle |" in (out / "results.md").read_text()


def test_recipes_name_bad_settings(tmp_path):
    res = _run(["recipes/dqn_scaled.py", "--train.stepz=3"])
    assert res.returncode == 2 and "unknown config key --train.stepz" in res.stderr
    res = _run(["recipes/evaluate.py", "--env.resolution=64"])
    assert res.returncode == 2 and "--checkpoint=PATH is required" in res.stderr
    res = _run(["recipes/train.py", f"--dataset={ROOT / 'datasets' / 'random_sapien_64px_300'},no/such/folds", "--steps=1",
                f"--out={tmp_path / 'train'}"])
    assert res.returncode == 2 and res.stderr.strip() == "error: no fold dataset at no/such/folds (missing metadata.json)", res.stderr
    assert not (tmp_path / "train").exists()


def test_every_evaluating_recipe_takes_paper_for_the_papers_six_goals(tmp_path):
    res = _run(["recipes/random_baseline.py", "--env.resolution=32", "--eval.goals=paper", "--eval.trials=1",
                "--eval.max_folds=1", "--eval.baselines=oracle", "--eval.progress=false", f"--out={tmp_path / 'b'}"])
    assert res.returncode == 0, res.stderr
    rows = [line.split(" | ")[0].strip("| ") for line in (tmp_path / "b" / "results.md").read_text().splitlines()
            if line.startswith("| ") and "/1" in line]
    assert rows == list(PAPER_GOALS), rows


def test_unknown_goals_and_baselines_are_refused_before_any_work(tmp_path):
    out, data = tmp_path / "run", tmp_path / "data"
    for bad, message in (("--eval.baselines=random,orcale", "--eval.baselines: unknown baseline(s) ['orcale']"),
                         ("--eval.goals=triangel", "--eval.goals: unknown goal(s) ['triangel']")):
        res = _run(["recipes/dqn_scaled.py", "--preset=tiny", bad, f"--out={out}", f"--collect.out={data}", *QUIET], timeout=120)
        assert res.returncode == 2 and message in res.stderr, res.stderr
        assert not out.exists() and not data.exists()


def test_the_main_jobs_preset_runs_the_experiment_on_the_physical_backend(tmp_path):
    """./run.sh's preset ``sapien`` end to end on SAPIEN + Newton, shrunk: 6 robot folds, 4 steps, one goal."""
    out, data = tmp_path / "run", tmp_path / "data"
    res = _run(["recipes/dqn_scaled.py", "--preset=sapien", "--collect.size=6", "--train.steps=4", "--eval.trials=1",
                "--eval.max_folds=1", "--eval.goals=small_inward", f"--out={out}", f"--collect.out={data}", *QUIET])
    assert res.returncode == 0, res.stdout + res.stderr
    config = json.loads((out / "config.json").read_text())
    assert config["collect"]["env"]["backend"] == "sapien" and config["collect"]["env"]["resolution"] == 64
    assert config["ablation"] is False and config["fine_grid"] is False and config["method"] == "scaled"
    assert config["train"]["dataset"] == str(data) and config["train"]["out"] == str(out / "train")
    assert config["train"]["cql_weight"] == 0.3 and config["collect"]["out"] == str(data)
    meta = json.loads((data / "metadata.json").read_text())
    assert meta["settings"]["env"]["backend"] == "sapien" and meta["settings"]["size"] == 6
    physics = meta["sessions"][0]["physics"]  # the simulator's own settings are recorded with the data
    assert physics["cloth"] == json.loads(json.dumps(asdict(ClothConfig())))
    assert physics["move_time"] == 0.9 and physics["grasp_radius"] == 0.016
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["results"]) == {"scaled", "random", "grid_oracle"} and summary["metrics"]["train_steps"] == 4
    assert "| small_inward |" in (out / "results.md").read_text()
    assert cv2.imread(str(out / "heatmap_small_inward.png")) is not None
    assert cv2.imread(str(out / "train" / "loss_curve.png")) is not None


def test_the_main_job_starts_from_the_committed_dataset_without_touching_it():
    """The preset's collection stage finds the committed 300-fold dataset complete: nothing is
    collected, appended or rewritten, byte for byte."""
    import hashlib

    from foldrl.config import parse_config
    from foldrl.data.collection import collect
    from foldrl.settings import PRESETS, ExperimentConfig

    cfg = parse_config(ExperimentConfig(), ["--preset=sapien", "--collect.progress=false"], PRESETS)
    folder = ROOT / cfg.collect.out
    assert folder == ROOT / "datasets" / "random_sapien_64px_300"

    def digest():
        return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}

    before = digest()
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        result = collect(cfg.collect)
    finally:
        os.chdir(cwd)
    assert result.complete and result.collected_now == 0 and result.transitions == 300
    assert digest() == before


def test_random_baseline_recipe_writes_its_table_and_names_bad_settings(tmp_path):
    args = ["recipes/random_baseline.py", "--env.resolution=32", "--eval.max_folds=1", "--eval.goals=triangle",
            "--eval.progress=false", f"--out={tmp_path / 'rb'}"]
    ok = _run([*args, "--eval.trials=2"])
    assert ok.returncode == 0, ok.stderr
    table = (tmp_path / "rb" / "results.md").read_text()
    assert "| goal | random | oracle | grid_oracle |" in table and re.search(r"\| triangle \| [0-2]/2 \| [0-2]/2 \| [0-2]/2 \|", table), table
    bad = _run([*args, "--eval.trials=0"])
    assert bad.returncode == 2 and "error: trials and max_folds must be >= 1, got 0" in bad.stderr and "Traceback" not in bad.stderr
    one = _run([*args, "--eval.trials=1", "--eval.baselines=grid_oracle", f"--out={tmp_path / 'go'}"])
    assert one.returncode == 0, one.stderr
    assert "| goal | grid_oracle |" in (tmp_path / "go" / "results.md").read_text()
    typo = _run([*args, "--eval.baselines=grid_orcale"])
    assert typo.returncode == 2 and "--eval.baselines: unknown baseline(s) ['grid_orcale']" in typo.stderr


def test_the_tiny_preset_gives_the_reference_results_and_losses(tmp_path):
    """Refactors keep behaviour: the tiny preset's results.csv and both losses.csv equal the files in
    tests/reference/tiny/ (the losses to 1e-4), written by the code before the refactor of the recipes, configs and
    logging, on the fp32 path (bf16, where a CPU has it, rounds differently). A deliberate change of
    the learner or the protocol rewrites them."""
    out, data = tmp_path / "tiny", tmp_path / "data"
    res = _run(["recipes/dqn_scaled.py", "--preset=tiny", "--train.compute=fp32", f"--out={out}", f"--collect.out={data}", *QUIET])
    assert res.returncode == 0, res.stderr
    ref = ROOT / "tests" / "reference" / "tiny"
    assert (out / "results.csv").read_text() == (ref / "results.csv").read_text()
    _assert_same_numbers(out / "train" / "losses.csv", ref / "losses_scaled.csv")
    _assert_same_numbers(out / "train_noscale" / "losses.csv", ref / "losses_noscale.csv")


def _assert_same_numbers(path: Path, ref: Path) -> None:
    """The same csv as ``ref``: the same header and steps, the values to 1e-4 relative. The files keep 6
    significant digits, and the thread count and the CPU's vector unit move a value's last digit
    (measured: -0.0868241 against -0.086824 on two threads of an AVX2 CPU)."""
    rows, expected = (p.read_text().splitlines() for p in (path, ref))
    assert rows[0] == expected[0] and len(rows) == len(expected), (path, rows[0], len(rows), len(expected))
    for row, exp in zip(rows[1:], expected[1:]):
        assert [float(v) for v in row.split(",")] == pytest.approx([float(v) for v in exp.split(",")], rel=1e-4, abs=1e-6), (row, exp)
