import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from foldrl.agent.training import TrainConfig, load_q, train
from foldrl.config import parse_config
from foldrl.data.collection import collect
from foldrl.evaluation.learning_curve import (
    CurveConfig,
    crease_shift_px,
    goal_discrimination,
    pick_offsets_px,
    run_learning_curve,
    snapshot_steps,
)
from foldrl.settings import COLLECT_PRESETS, CollectConfig, EnvConfig, EvalConfig

os.environ["WANDB_MODE"] = "disabled"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("curve")
    cfg = parse_config(CollectConfig(), ["--preset=cpu", "--env.resolution=32", f"--out={root / 'ds'}", "--size=40",
                                         "--progress=false", "--sheet_transitions=0"], COLLECT_PRESETS)
    collect(cfg)
    run = root / "scaled"
    result = train(TrainConfig(dataset=str(root / "ds"), out=str(run), steps=6, snapshots=(2, 4, 6), checkpoint_every=3,
                               progress=False, early_stop_loss=0.0))
    return root, run, result


def test_training_keeps_its_snapshots_and_the_paper_rule_step(trained):
    root, run, result = trained
    assert sorted(snapshot_steps(run)) == [2, 4, 6]
    q = load_q(snapshot_steps(run)[4])
    assert q.geometry.resolution == 32 and q.scaled
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["steps"] == 6 and "paper_stop_step" in summary and summary["compute"] in ("fp32", "bf16")


def test_the_learning_curve_evaluates_each_snapshot_once_and_resumes(trained):
    root, run, _ = trained
    out = root / "lc"
    cfg = CurveConfig(runs=(str(run),), env=EnvConfig(backend="ideal", resolution=32),
                      eval=EvalConfig(trials=1, max_folds=1, goals=("triangle",), seed=1, progress=False),
                      baselines=("grid_oracle",), steps=(2, 6), out=str(out))
    points = run_learning_curve(cfg)
    assert [p["step"] for p in points] == [2, 6]
    for p in points:
        for diag in (p["diagnostic"]["triangle"], p["grid_goal_diagnostic"]["triangle"]):
            assert 0.0 <= diag["oracle_rank"] <= 1.0 and diag["greedy_q"] >= diag["oracle_q"] - 1e-6
            # the pick offsets of a greedy pick on the towel (a 30 cm towel in a 33 cm view)
            assert abs(diag["greedy_along_cm"]) < 45 and abs(diag["greedy_across_cm"]) < 45
            assert diag["greedy_fold"].endswith(" cm")
        disc = p["goal_discrimination"]  # the data-side diagnostic: greedy Q is at least Q at the taken pick
        assert 20 <= disc["transitions"] <= 40 and disc["max_q_reached"] >= disc["q_taken_reached"] - 1e-6
        assert 0.0 <= disc["overrated"] <= 1.0 and 0.0 <= disc["greedy_taken_fold"] <= disc["greedy_taken_bin"] <= 1.0
        assert disc["greedy_taken_crease"] <= disc["greedy_taken_bin"]
        assert (disc["crease_shift_cm"] is None) == (disc["greedy_taken_bin"] == 0)
    grid_oracle = json.loads((out / "baselines" / "grid_oracle.json").read_text())
    assert grid_oracle["successes"] == {"triangle": 1}
    assert "| scaled (scaled) | 6 | " in (out / "curve.md").read_text()
    assert cv2.imread(str(out / "curve.png")) is not None
    assert cv2.imread(str(out / "scaled" / "qmaps_step_6.png")) is not None
    assert f"{points[1]['goal_discrimination']['max_q_reached']:.2f} / " in (out / "curve.md").read_text()
    grid_goals = np.load(out / "grid_goal_images.npz")
    assert grid_goals["triangle"].shape == (32, 32, 3) and '"grid": {"rotations": 8' in str(grid_goals["settings"])
    table = (out / "curve.md").read_text().split("The greedy first fold on the exact flat start")[1]
    assert table.count("| scaled (scaled) | ") == 2 and " · " in table
    # a result without the pick diagnostics gets them again, without evaluating its trials again
    saved = json.loads((out / "scaled" / "step_6.json").read_text())
    def journals():  # the baselines' journals and the run's
        return [(d.stat().st_mtime_ns, sorted(p.name for p in d.iterdir())) for d in (out / "trials", out / "scaled" / "trials")]

    journal = journals()
    (out / "scaled" / "step_6.json").write_text(json.dumps({k: v for k, v in saved.items() if k != "grid_goal_diagnostic"}))
    run_learning_curve(cfg)
    assert json.loads((out / "scaled" / "step_6.json").read_text()) == saved
    assert journals() == journal
    # a result without the data-side diagnostic gets it, without evaluating the trials again
    saved = json.loads((out / "scaled" / "step_2.json").read_text())
    (out / "scaled" / "step_2.json").write_text(json.dumps({k: v for k, v in saved.items() if k != "goal_discrimination"}))
    run_learning_curve(cfg)
    assert json.loads((out / "scaled" / "step_2.json").read_text()) == saved
    stamp = (out / "scaled" / "step_2.json").stat().st_mtime_ns
    # the same command again evaluates nothing; another step list only adds the new snapshot
    run_learning_curve(cfg)
    assert (out / "scaled" / "step_2.json").stat().st_mtime_ns == stamp
    points = run_learning_curve(CurveConfig(**{**cfg.__dict__, "steps": ()}))
    assert [p["step"] for p in points] == [2, 4, 6]
    # the baselines alone (no runs) act on the training grid and give the same counts
    alone = CurveConfig(**{**cfg.__dict__, "runs": (), "out": str(root / "lc_baselines")})
    assert run_learning_curve(alone) == [] and json.loads((root / "lc_baselines" / "baselines" / "grid_oracle.json").read_text()) == grid_oracle
    # goal images of other settings are refused, naming the file
    with pytest.raises(ValueError, match="goal_images.npz holds the goal images of other settings"):
        run_learning_curve(CurveConfig(**{**cfg.__dict__, "env": EnvConfig(backend="ideal", resolution=32, towel_size=0.28)}))


def test_two_runs_of_one_method_keep_their_own_trial_journals(trained, tmp_path):
    root, run, _ = trained
    other = tmp_path / "scaled_seed1"  # the same method trained again with another seed: another policy
    train(TrainConfig(dataset=str(root / "ds"), out=str(other), steps=2, snapshots=(2,), seed=1, progress=False,
                      early_stop_loss=0.0))
    out = tmp_path / "lc"
    cfg = CurveConfig(runs=(str(run), str(other)), env=EnvConfig(backend="ideal", resolution=32),
                      eval=EvalConfig(trials=1, max_folds=1, goals=("triangle",), seed=1, progress=False),
                      baselines=(), steps=(2,), out=str(out))
    run_learning_curve(cfg)
    # the first run's finished trials survive the second's evaluation (a shared journal was replaced)
    headers = [json.loads(p.read_text().splitlines()[0])["settings"] for p in out.glob("**/scaled_step_2.jsonl")]
    assert len({h["policy"] for h in headers}) == 2 and all(h["method"] == "scaled step 2" for h in headers)
    assert sorted(p["run"] for p in run_learning_curve(cfg)) == sorted([str(run), str(other)])
    # runs told apart by their folder's name: two folders of one name are refused before anything is written
    twin = tmp_path / "elsewhere" / run.name
    twin.parent.mkdir()
    (twin / "snapshots").mkdir(parents=True)
    (twin / "snapshots" / "step_2.pt").write_bytes(snapshot_steps(run)[2].read_bytes())
    with pytest.raises(ValueError, match=r"run folders named \['scaled'\] would share results"):
        run_learning_curve(CurveConfig(**{**cfg.__dict__, "runs": (str(run), str(twin)), "out": str(tmp_path / "o")}))
    assert not (tmp_path / "o").exists()


def test_the_crease_shift_is_the_picks_move_along_the_fold():
    # folds to the right (0 deg), up (90 deg: towards row 0) and down-left (225 deg), picks at (10, 10)
    actions = torch.tensor([[10.0, 10.0, 0.0, 0.13], [10.0, 10.0, math.pi / 2, 0.13], [10.0, 10.0, 5 * math.pi / 4, 0.13]])
    # first: the picks moved 3 px right, 3 px right, 3 px down and 3 left (along, across, along the fold);
    # second: 3 px down, 4 px up, 3 px up and 3 left (across, along, across): only the part along the fold counts
    first = crease_shift_px(torch.tensor([[10.0, 13.0], [10.0, 13.0], [13.0, 7.0]]), actions)
    second = crease_shift_px(torch.tensor([[13.0, 10.0], [6.0, 10.0], [7.0, 7.0]]), actions)
    assert torch.allclose(first, torch.tensor([3.0, 0.0, 3 * math.sqrt(2)], dtype=torch.float64), atol=1e-6)
    assert torch.allclose(second, torch.tensor([0.0, 4.0, 0.0], dtype=torch.float64), atol=1e-6)


def test_pick_offsets_are_signed_along_the_fold_and_to_its_right():
    # a fold to the right (0 deg) and one up (90 deg: towards row 0), picks at (10, 10)
    actions = torch.tensor([[10.0, 10.0, 0.0, 0.13], [10.0, 10.0, math.pi / 2, 0.13]])
    # 3 px further along each fold, then 2 px to each direction's right (down for the first, right for the second)
    along = pick_offsets_px(torch.tensor([[10.0, 13.0], [7.0, 10.0]]), actions)
    right = pick_offsets_px(torch.tensor([[12.0, 10.0], [10.0, 12.0]]), actions)
    back = pick_offsets_px(torch.tensor([[10.0, 8.0], [11.0, 9.0]]), actions)
    assert torch.allclose(along, torch.tensor([[3.0, 0.0], [3.0, 0.0]], dtype=torch.float64), atol=1e-6)
    assert torch.allclose(right, torch.tensor([[0.0, 2.0], [0.0, 2.0]], dtype=torch.float64), atol=1e-6)
    assert torch.allclose(back, torch.tensor([[-2.0, 0.0], [-1.0, -1.0]], dtype=torch.float64), atol=1e-6)


def test_hindsight_accuracy_counts_picks_by_their_crease(trained):
    root, run, _ = trained
    q = load_q(snapshot_steps(run)[6])
    loose = goal_discrimination(q, root / "ds", crease_m=1.0)  # any pick of the bin: the bin count
    assert loose["greedy_taken_crease"] == loose["greedy_taken_bin"]
    # a pick within 2 px moves the crease by at most 2 px (2.06 cm at 32 px over 0.33 m)
    near = goal_discrimination(q, root / "ds", crease_m=0.021)
    assert near["greedy_taken_fold"] <= near["greedy_taken_crease"] <= near["greedy_taken_bin"]
    exact = goal_discrimination(q, root / "ds", crease_m=0.0)
    assert exact["greedy_taken_crease"] <= near["greedy_taken_crease"]


def test_the_learning_curve_names_bad_settings(trained, tmp_path):
    root, run, _ = trained
    with pytest.raises(ValueError, match="holds no snapshots"):
        run_learning_curve(CurveConfig(runs=(str(tmp_path),), out=str(tmp_path / "o")))
    with pytest.raises(ValueError, match="unknown goal 'triangel'"):
        run_learning_curve(CurveConfig(runs=(str(run),), eval=EvalConfig(goals=("triangel",)), out=str(tmp_path / "o")))
    with pytest.raises(ValueError, match="--runs=DIR"):
        run_learning_curve(CurveConfig(baselines=(), out=str(tmp_path / "o")))
    with pytest.raises(ValueError, match="--compute must be one of .*got 'fp16'"):
        run_learning_curve(CurveConfig(runs=(str(run),), compute="fp16", out=str(tmp_path / "o")))
    assert not (tmp_path / "o").exists()  # nothing written before the settings are checked
    repo = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, "recipes/learning_curve.py", f"--runs={run}", "--eval.baselines=random"], cwd=repo,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--eval.baselines cannot be set here" in res.stderr, res.stderr


def test_evaluate_recipe_takes_the_resolution_from_the_checkpoint(trained, tmp_path):
    root, run, _ = trained
    args = [sys.executable, "recipes/evaluate.py", f"--checkpoint={run / 'checkpoint.pt'}", "--eval.trials=1",
            "--eval.max_folds=1", "--eval.goals=triangle", "--eval.progress=false", f"--out={tmp_path / 'ev'}"]
    repo = Path(__file__).resolve().parents[1]
    res = subprocess.run(args, cwd=repo, capture_output=True, text=True, timeout=300, env={**os.environ, "WANDB_MODE": "disabled"})
    assert res.returncode == 0, res.stderr
    table = (tmp_path / "ev" / "results.md").read_text()
    assert "at 32 px" in table and "| goal | scaled 8x3 | random | oracle | grid_oracle |" in table, table
    bad = subprocess.run([*args, "--env.resolution=64"], cwd=repo, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "WANDB_MODE": "disabled"})
    assert bad.returncode == 2 and "trained at 32 px; set --env.resolution=32" in bad.stderr


def test_averaged_policy_is_the_mean_of_one_runs_snapshots(trained, tmp_path):
    from envs import ResetMode, make_env, reset_request
    from foldrl.agent.checkpoints import load_checkpoint, save_checkpoint
    from foldrl.agent.policies import GreedyFoldPolicy
    from foldrl.agent.training import average_policies

    def average(*args):
        return subprocess.run([sys.executable, "recipes/average_policies.py", *args], capture_output=True, text=True)

    root, run, _ = trained
    snaps = [str(snapshot_steps(run)[k]) for k in (2, 4, 6)]
    out = tmp_path / "avg.pt"
    done = average(f"--policies={','.join(snaps)}", f"--out={out}")
    assert done.returncode == 0, done.stderr
    state, parts = load_checkpoint(out), [load_checkpoint(p) for p in snaps]
    assert [a["step"] for a in state["meta"]["averaged"]] == [2, 4, 6] and state["step"] == 6
    for name, tensor in state["q"].items():
        assert torch.allclose(tensor, sum(p["q"][name] for p in parts) / 3, atol=1e-6), name
    assert not torch.equal(state["q"]["net.module.head.weight"], parts[2]["q"]["net.module.head.weight"])
    # it acts like any snapshot: a greedy pick on the towel
    q = load_q(out)
    env = make_env("ideal", resolution=32, seed=0)
    td = env.reset(reset_request(ResetMode.FLAT))
    td["goal_pixels"] = td["pixels"].clone()
    row, col = GreedyFoldPolicy(q)(td)["action"][:2].round().long().clamp(0, 31).tolist()
    assert bool(td["fabric_mask"][row, col])
    # an existing file is refused and kept; one policy is not an average
    stamp = out.stat().st_mtime_ns
    again = average(f"--policies={','.join(snaps)}", f"--out={out}")
    assert again.returncode == 2 and "exists" in again.stderr and out.stat().st_mtime_ns == stamp
    one = average(f"--policies={snaps[0]}", f"--out={tmp_path / 'one.pt'}")
    assert one.returncode == 2 and "at least two policies" in one.stderr and not (tmp_path / "one.pt").exists()
    # policies of another resolution or another training seed are refused by name
    for key, value in (("resolution", 64), ("config", {**parts[1]["meta"]["config"], "seed": 7})):
        other = {**parts[1], "meta": {**parts[1]["meta"], key: value}}
        save_checkpoint(other, tmp_path / "other.pt")
        with pytest.raises(ValueError, match=r"other\.pt: .*(resolution 64|seed 7).*one training run"):
            average_policies([snaps[0], tmp_path / "other.pt"])


def test_an_ensemble_acts_on_the_mean_of_its_members_q_maps(trained, tmp_path):
    """Several checkpoints act as one net whose Q-maps are the mean of theirs (whole and cropped, so
    the greedy fold is the argmax of the mean); ``recipes/evaluate.py`` takes them comma-separated,
    and a member of another resolution is refused by name before any trial."""
    from foldrl.agent.checkpoints import load_checkpoint, save_checkpoint
    from foldrl.agent.qfunction import argmax_bins
    from foldrl.agent.training import load_mean_q
    from foldrl.data.dataset import FoldDataset

    root, run, _ = trained
    snaps = [snapshot_steps(run)[k] for k in (2, 6)]
    td = FoldDataset.open(root / "ds")[torch.arange(0, 40, 4)]
    td.set("goal_pixels", td["next", "pixels"])
    members = [load_q(p, "fp32") for p in snaps]
    mean = load_mean_q(snaps, "fp32")
    assert mean.net.size == 2
    with torch.no_grad():
        for crop in (False, True):
            parts = [m.all_maps(*m._inputs(td), crop=crop) for m in members]
            maps, valid = mean.all_maps(*mean._inputs(td), crop=crop)
            for j in range(len(maps)):
                expect = (parts[0][0][j] + parts[1][0][j]) / 2
                seen = valid[j]
                assert torch.equal(seen, parts[0][1][j])
                assert torch.allclose(maps[j][seen], expect[seen], atol=1e-6), (crop, j)
                assert not torch.allclose(maps[j][seen], parts[0][0][j][seen], atol=1e-4)  # the members differ
        best, _ = mean.greedy(td)
        ref = argmax_bins([(a + b) / 2 for a, b in zip(parts[0][0], parts[1][0])], parts[0][1])
        assert torch.equal(best.rot, ref.rot) and torch.equal(best.scale, ref.scale)
        assert torch.equal(best.row, ref.row) and torch.equal(best.col, ref.col)
    # a member of another resolution is refused by name
    state = load_checkpoint(snaps[1])
    save_checkpoint({**state, "meta": {**state["meta"], "resolution": 64}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other\.pt: its resolution 64 differs from .*step_2\.pt's 32"):
        load_mean_q([snaps[0], tmp_path / "other.pt"])
    args = [sys.executable, "recipes/evaluate.py", f"--checkpoint={snaps[0]},{snaps[1]}", "--eval.trials=1",
            "--eval.max_folds=1", "--eval.goals=triangle", "--eval.progress=false", "--eval.baselines=",
            f"--out={tmp_path / 'ev'}"]
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    res = subprocess.run(args, cwd=repo, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    assert "| goal | scaled 8x3 (mean of 2) |" in (tmp_path / "ev" / "results.md").read_text()
    bad = subprocess.run([*args[:2], f"--checkpoint={snaps[0]},{tmp_path / 'other.pt'}", *args[3:-1],
                          f"--out={tmp_path / 'bad'}"], cwd=repo, capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2 and "its resolution 64 differs" in bad.stderr and not (tmp_path / "bad" / "trials").exists()
