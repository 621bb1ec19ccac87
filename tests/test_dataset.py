import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import pytest
import torch

from foldrl.config import parse_config
from foldrl.data.collection import collect
from foldrl.data.dataset import DatasetSettingsError, FoldDataset, transition_checksums
from foldrl.settings import COLLECT_PRESETS, CollectConfig

ROOT = Path(__file__).resolve().parents[1]


def _cfg(out, *extra):
    return parse_config(CollectConfig(), ["--preset=cpu", f"--out={out}", "--progress=false", *extra], COLLECT_PRESETS)


def _row_hashes(ds):
    data = ds.storage[: len(ds)]
    out = []
    for i in range(len(ds)):
        h = hashlib.sha1()
        for key in ("pixels", "action", ("next", "pixels")):
            h.update(data[key][i].numpy().tobytes())
        out.append(h.hexdigest())
    return out


def test_collect_writes_a_complete_dataset(tmp_path):
    result = collect(_cfg(tmp_path / "ds", "--size=20"))
    assert result.transitions == 20 and result.complete
    ds = FoldDataset.open(tmp_path / "ds")
    assert len(ds) == 20
    t = ds[3]
    assert t["pixels"].shape == (64, 64, 3) and t["pixels"].dtype == torch.uint8
    assert t["fabric_mask"].dtype == torch.bool and t["action"].shape == (4,)
    assert t["next", "pixels"].shape == (64, 64, 3)
    assert 0 <= int(t["rotation_index"]) < 8 and 0 <= int(t["scale_index"]) < 3
    # soft reset every 5 folds: the fold counter cycles 0..4
    assert ds.storage[:20]["fold_count"].reshape(-1).tolist() == [0, 1, 2, 3, 4] * 4
    meta = json.loads((tmp_path / "ds" / "metadata.json").read_text())
    assert meta["settings"]["env"]["backend"] == "ideal" and meta["settings"]["env"]["resolution"] == 64
    assert meta["settings"]["grid"]["scales"] == [2.0, 1.0, 0.5]
    assert meta["sessions"][0]["versions"]["torchrl"] == "0.15.0"
    assert sum(meta["counters"].values()) == 20
    assert cv2.imread(str(tmp_path / "ds" / "transitions.png")) is not None
    # consecutive transitions chain: next observation of fold k is the observation of fold k+1 (same episode)
    data = ds.storage[:20]
    assert torch.equal(data["next", "pixels"][0], data["pixels"][1])
    # the dataset samples as a TorchRL replay buffer
    batch = ds.sampler_buffer(batch_size=10).sample()
    assert batch.batch_size == torch.Size([10])
    # running again on a complete dataset collects nothing and changes nothing
    before = _row_hashes(ds)
    assert collect(_cfg(tmp_path / "ds", "--size=20")).collected_now == 0
    assert _row_hashes(FoldDataset.open(tmp_path / "ds")) == before


def test_collection_with_the_flat_reset_starts_each_episode_flat(tmp_path):
    """``--reset=flat_jittered`` starts every episode from the evaluation's jittered flat towel (soft
    resets leave piles), records the reset in the settings (soft datasets' settings stay as they were),
    and a resume asking for the other reset is refused; a bad reset is refused before any work."""
    collect(_cfg(tmp_path / "soft", "--size=10", "--sheet_transitions=0", "--seed=1"))
    collect(_cfg(tmp_path / "flat", "--size=10", "--sheet_transitions=0", "--seed=1", "--reset=flat_jittered"))
    soft, flat = FoldDataset.open(tmp_path / "soft"), FoldDataset.open(tmp_path / "flat")
    assert "reset" not in soft.metadata["settings"] and flat.metadata["settings"]["reset"] == "flat_jittered"
    flat_area = 64 * 64 * (0.30 / 0.33) ** 2
    starts = flat.storage[:10]["fabric_mask"][[0, 5]].flatten(1).sum(1).float() / flat_area
    assert ((starts > 0.93) & (starts < 1.07)).all(), starts
    assert not torch.equal(flat.storage[:10]["pixels"][0], flat.storage[:10]["pixels"][5])  # jittered apart
    soft_starts = soft.storage[:10]["fabric_mask"][[0, 5]].flatten(1).sum(1).float() / flat_area
    assert (soft_starts < 0.9).all(), soft_starts  # the soft reset's piles, for contrast
    with pytest.raises(DatasetSettingsError, match="reset"):
        collect(_cfg(tmp_path / "flat", "--size=10", "--seed=1"))
    with pytest.raises(ValueError, match="collect.reset must be one of soft, flat_jittered, got 'flat'"):
        collect(_cfg(tmp_path / "bad", "--size=10", "--reset=flat"))
    assert not (tmp_path / "bad").exists()


def test_refuses_other_settings_and_foreign_directories(tmp_path):
    collect(_cfg(tmp_path / "ds", "--size=5", "--sheet_transitions=0"))
    with pytest.raises(DatasetSettingsError, match=r"env\.resolution: dataset has 64, asked for 32"):
        collect(_cfg(tmp_path / "ds", "--size=5", "--env.resolution=32"))
    with pytest.raises(DatasetSettingsError, match="size: dataset has 5, asked for 9"):
        collect(_cfg(tmp_path / "ds", "--size=9"))
    assert len(FoldDataset.open(tmp_path / "ds")) == 5  # untouched
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a fold dataset"):
        collect(_cfg(tmp_path / "other", "--size=5"))
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_a_resume_with_other_physics_is_named_and_each_sessions_physics_kept(tmp_path):
    """The settings naming a dataset match, but its earlier session recorded other physical settings (as
    when a simulator's defaults change between sessions): the resume appends, warns naming each
    changed parameter, and metadata.json keeps both sessions' settings."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        collect(_cfg(tmp_path / "fresh", "--size=3", "--sheet_transitions=0"))
    assert not [w for w in seen if "physical settings" in str(w.message)]  # nothing earlier to differ from
    cfg = _cfg(tmp_path / "ds", "--size=6", "--sheet_transitions=0")
    earlier = {"cloth": {"substep": 1 / 300, "iterations": 4}}
    FoldDataset.open_or_create(cfg.output_dir(), cfg.dataset_settings()).begin_session(seed=0, workers=1, physics=earlier)
    with pytest.warns(UserWarning, match=r"(?s)other physical settings.*cloth: dataset has .*'substep'.*asked for '<missing>'"):
        result = collect(cfg)
    assert result.complete and result.collected_now == 6
    sessions = json.loads((tmp_path / "ds" / "metadata.json").read_text())["sessions"]
    assert [s["physics"] for s in sessions] == [earlier, {}]  # the analytic env has no physics of its own


def test_two_workers_collect_the_dataset_one_does(tmp_path):
    """Episodes are seeded one by one and written in order, so the worker count changes nothing on disk."""
    hashes = {}
    for workers in (1, 2):
        result = collect(_cfg(tmp_path / f"ds{workers}", "--size=13", f"--workers={workers}", "--sheet_transitions=0"))
        assert result.transitions == 13 and result.complete
        ds = FoldDataset.open(tmp_path / f"ds{workers}")
        hashes[workers] = _row_hashes(ds)
        assert ds.metadata["sessions"][0]["physics"] == {}  # asked of a worker's env with two
        assert ds.metadata["sessions"][0]["seeding"] == "episode"
        assert ds.storage[:13]["fold_count"].reshape(-1).tolist() == [0, 1, 2, 3, 4] * 2 + [0, 1, 2]
    assert hashes[2] == hashes[1] and len(set(hashes[1])) == 13
    # a resume through the workers compares the earlier session's physics too
    cfg = _cfg(tmp_path / "resumed", "--size=4", "--workers=2", "--sheet_transitions=0")
    FoldDataset.open_or_create(cfg.output_dir(), cfg.dataset_settings()).begin_session(
        seed=0, workers=1, physics={"move_time": 0.9})
    with pytest.warns(UserWarning, match=r"(?s)other physical settings.*move_time: dataset has 0.9"):
        assert collect(cfg).complete
    with pytest.raises(ValueError, match="--workers=2: the hardware backend has one robot"):
        collect(_cfg(tmp_path / "robot", "--env.backend=hardware", "--workers=2"))


def _cut(source: FoldDataset, path, count: int) -> None:
    """A dataset with ``source``'s settings and its first ``count`` transitions, as a collection
    stopped there leaves it."""
    ds = FoldDataset.open_or_create(path, source.metadata["settings"])
    ds.begin_session(seed=0, workers=1, physics={})
    ds.append(source.storage[0:count])
    ds.end_session()


def test_a_resumed_episode_is_remade_and_a_different_remake_named(tmp_path, monkeypatch):
    """A collection stopped inside an episode continues it: the simulator remakes the committed
    folds from the episode's seed without writing them again, so the dataset is the uninterrupted
    one; if the remake differs from what is stored (other software), the stored folds are kept and
    the warning names them."""
    import foldrl.data.collection as collection

    whole = FoldDataset.open(collect(_cfg(tmp_path / "whole", "--size=12", "--sheet_transitions=0")).path)
    hashes = _row_hashes(whole)
    _cut(whole, tmp_path / "cut", 7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert collect(_cfg(tmp_path / "cut", "--size=12", "--sheet_transitions=0")).collected_now == 5
    assert _row_hashes(FoldDataset.open(tmp_path / "cut")) == hashes

    _cut(whole, tmp_path / "other", 7)
    seed = collection.episode_seed
    monkeypatch.setattr(collection, "episode_seed", lambda s, e: seed(s + 1, e))
    with pytest.warns(UserWarning, match=r"remade the committed transitions \[5, 6\] differently"):
        result = collect(_cfg(tmp_path / "other", "--size=12", "--sheet_transitions=0"))
    assert result.collected_now == 5
    other = _row_hashes(FoldDataset.open(tmp_path / "other"))
    assert other[:7] == hashes[:7] and other[7:10] != hashes[7:10]


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("stop", ["SIGKILL", "SIGINT"])
def test_killed_collection_resumes_keeping_every_transition_once(tmp_path, workers, stop):
    out = tmp_path / "ds"
    size = 600
    cmd = [sys.executable, str(ROOT / "recipes" / "collect.py"), "--preset=cpu", f"--out={out}", f"--size={size}",
           "--progress=false", "--sheet_transitions=0", f"--workers={workers}"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # SIGINT to a collection started as a shell's background job, with SIGINT ignored (Python then
    # installs no handler for it): it still stops after the fold under way
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    finally:
        signal.signal(signal.SIGINT, previous)
    length_file = out / "storage" / "storage_metadata.json"
    deadline = time.time() + 120
    committed = 0
    while time.time() < deadline and proc.poll() is None:
        if length_file.exists():
            try:
                committed = json.loads(length_file.read_text())["len"]
            except (json.JSONDecodeError, OSError):
                pytest.fail("the committed length file was seen half-written")
            if committed >= 40:
                break
        time.sleep(0.01)
    assert proc.poll() is None, "collection finished before it could be killed: " + proc.stdout.read().decode()
    proc.send_signal(getattr(signal, stop))
    output = proc.communicate(timeout=60)[0].decode()
    if stop == "SIGINT":
        assert proc.returncode == 130, output
        assert "interrupted: " in output and "run the same command to resume" in output
    killed = FoldDataset.open(out)
    n_killed = len(killed)
    assert 40 <= n_killed < size
    kept = _row_hashes(killed)
    del killed

    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{size} transitions" in done.stdout
    ds = FoldDataset.open(out)
    assert len(ds) == size
    hashes = _row_hashes(ds)
    assert hashes[:n_killed] == kept  # every transition committed before the kill is still there, unchanged
    # and none is duplicated. Folds made while the towel lies out of view are alike to the byte (an
    # empty picture, the policy's fallback pick at the centre, NO_OP; seen once: two such pairs in 600)
    shown = [h for h, m in zip(hashes, ds.storage[:size]["fabric_mask"].flatten(1).any(1).tolist()) if m]
    assert len(shown) > 0.9 * size and len(set(shown)) == len(shown)
    sessions = ds.metadata["sessions"]
    assert len(sessions) == 2 and sessions[1]["transitions_before"] == n_killed
    assert sum(ds.metadata["counters"].values()) == size
    # and the kill changed nothing: an uninterrupted collection writes the same transitions
    whole = collect(_cfg(tmp_path / "whole", f"--size={size}", "--sheet_transitions=0"))
    assert _row_hashes(FoldDataset.open(whole.path)) == hashes


def test_a_commit_after_the_first_writes_only_the_length_file(tmp_path):
    # TorchRL's checkpointer rewrote every meta.json of the memory-mapped storage in place on each commit:
    # a collection killed during that rewrite left an empty meta.json and a dataset that would not open
    source = collect(_cfg(tmp_path / "source", "--size=20"))
    src = FoldDataset.open(source.path)
    ds = FoldDataset.open_or_create(tmp_path / "ds", src.metadata["settings"])
    ds.append(src.storage[0:5])
    metas = sorted((tmp_path / "ds" / "storage").rglob("meta.json"))
    assert len(metas) >= 2  # the root's and the "next" sub-tensordict's

    def stamp():
        return [(m.read_bytes(), m.stat().st_mtime_ns, m.stat().st_ino) for m in metas]

    before = stamp()
    for start in (5, 10):
        ds.append(src.storage[start : start + 5])
    assert stamp() == before
    assert json.loads((tmp_path / "ds" / "storage" / "storage_metadata.json").read_text())["len"] == 15
    del ds
    reopened = FoldDataset.open(tmp_path / "ds")
    assert len(reopened) == 15 and _row_hashes(reopened) == _row_hashes(src)[:15]
    del reopened
    # a dataset an older version left with an empty index file is refused naming that file
    metas[-1].write_text("")
    with pytest.raises(ValueError, match=r"cannot be opened.*next/meta\.json.*untouched"):
        FoldDataset.open(tmp_path / "ds")


def test_flagged_transitions_are_kept_but_never_sampled(tmp_path):
    """A simulator failure's transition stays on disk (counted) but the learner never draws it."""
    from envs import FoldStatus

    collect(_cfg(tmp_path / "ds", "--size=10"))
    ds = FoldDataset.open(tmp_path / "ds", writable=True)
    row = ds.storage[3:4].clone()
    row["next", "fold_status"] = torch.tensor([[int(FoldStatus.SIM_UNSTABLE)]])
    row["checksum"] = transition_checksums(row)  # as collection would have recorded it
    ds.storage.set(torch.tensor([3]), row)
    ds.end_session()
    ds = FoldDataset.open(tmp_path / "ds")
    assert len(ds) == 10 and ds.metadata["counters"]["SIM_UNSTABLE"] == 1
    assert 3 not in ds.usable().tolist() and len(ds.usable()) == 9
    flagged_action = ds[3]["action"]
    batch = ds.sampler_buffer(batch_size=200).sample()
    assert not (batch["action"] == flagged_action).all(dim=1).any()
    assert (batch["next", "fold_status"] != int(FoldStatus.SIM_UNSTABLE)).all()


def test_coverage_weighted_sampling_draws_each_transition_in_proportion_to_the_towel_it_shows(tmp_path):
    """With coverage_power p each usable transition is drawn with probability proportional to its
    observation's share of the flat towel to the power p; flagged ones still never; p = 0 stays uniform."""
    from envs import FoldStatus

    collect(_cfg(tmp_path / "ds", "--size=12"))
    ds = FoldDataset.open(tmp_path / "ds", writable=True)
    row = ds.storage[5:6].clone()
    row["next", "fold_status"] = torch.tensor([[int(FoldStatus.SIM_UNSTABLE)]])
    row["checksum"] = transition_checksums(row)
    ds.storage.set(torch.tensor([5]), row)
    ds.end_session()
    ds = FoldDataset.open(tmp_path / "ds")
    env = ds.metadata["settings"]["env"]
    flat = (env["towel_size"] * env["resolution"] / env["workspace_size"]) ** 2
    masks = ds.storage[: len(ds)]["fabric_mask"]
    coverage = ds.coverage()
    assert torch.allclose(coverage, (masks.flatten(1).sum(1) / flat).clamp(max=1.0).double())
    assert coverage[0] > 0.95 and coverage.min() < 0.7  # a flat start, and folded states beside it
    keep = ds.usable()
    expected = coverage[keep] ** 2 / (coverage[keep] ** 2).sum()
    actions = ds.storage[: len(ds)]["action"][keep]
    for power, want in ((2.0, expected), (0.0, torch.full_like(expected, 1 / len(keep)))):
        buffer = ds.sampler_buffer(100, coverage_power=power, generator=torch.Generator().manual_seed(0))
        counts = torch.zeros(len(keep))
        for _ in range(100):
            drawn = buffer.sample()["action"]
            counts += (drawn[:, None, :] == actions[None]).all(-1).sum(0)
        assert counts.sum() == 10_000  # every draw is one of the usable transitions
        assert (counts / counts.sum() - want).abs().max() < 0.02, (power, counts / counts.sum(), want)
    with pytest.raises(ValueError, match="coverage_power must be a finite number >= 0, got -1"):
        ds.sampler_buffer(10, coverage_power=-1)


def test_datasets_of_one_kind_read_as_one_and_others_are_refused_by_name(tmp_path):
    collect(_cfg(tmp_path / "a", "--size=10", "--sheet_transitions=0"))
    collect(_cfg(tmp_path / "b", "--size=15", "--seed=1", "--sheet_transitions=0"))
    a, b = FoldDataset.open(tmp_path / "a"), FoldDataset.open(tmp_path / "b")
    before = _row_hashes(a) + _row_hashes(b)
    both = FoldDataset.open_many(f"{tmp_path / 'a'},{tmp_path / 'b'}")
    assert len(both) == 25 and both.complete
    for key in ("pixels", "action", ("next", "pixels"), "checksum"):
        assert torch.equal(both[:25][key], torch.cat([a[:10][key], b[:15][key]])), key
    settings = both.metadata["settings"]
    assert settings["seed"] == [0, 1] and settings["size"] == 25
    assert settings["parts"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert both.usable().tolist() == a.usable().tolist() + (b.usable() + 10).tolist()
    drawn = both.sampler_buffer(batch_size=400).sample()["action"]
    for part in (a, b):  # both parts are sampled
        assert (drawn[:, None] == part[: len(part)]["action"][None]).all(-1).any()
    assert FoldDataset.open_many(tmp_path / "a").path == a.path  # one path: that dataset itself

    collect(_cfg(tmp_path / "c", "--size=5", "--env.resolution=32", "--sheet_transitions=0"))
    with pytest.raises(DatasetSettingsError, match=r"beside .*a: .*env\.resolution: a has 64, c has 32"):
        FoldDataset.open_many(f"{tmp_path / 'a'},{tmp_path / 'c'}")
    with pytest.raises(ValueError, match="named twice"):
        FoldDataset.open_many(f"{tmp_path / 'a'},{tmp_path / 'b'},{tmp_path / 'a'}")
    with pytest.raises(ValueError, match="empty path"):
        FoldDataset.open_many(f"{tmp_path / 'a'},")
    assert _row_hashes(FoldDataset.open(tmp_path / "a")) + _row_hashes(FoldDataset.open(tmp_path / "b")) == before
