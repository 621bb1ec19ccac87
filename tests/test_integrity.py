"""Nothing lost, nothing silently wrong: damaged datasets, unsafe checkpoints, interrupts, bad input.

Each test runs the real recipes as processes on a small analytic dataset and checks the outcome a
user sees (exit code, a one-line message, no traceback) and that no collected byte changed.
"""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from foldrl.agent.checkpoints import CheckpointError, load_checkpoint
from foldrl.config import parse_config
from foldrl.data.collection import collect
from foldrl.data.dataset import DatasetDamagedError, FoldDataset
from foldrl.settings import COLLECT_PRESETS, CollectConfig

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, WANDB_MODE="disabled", PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")


def _run(args, timeout=300, env=None):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env or ENV, capture_output=True, text=True, timeout=timeout)


def _digest(folder: Path) -> dict:
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(res, code=2) -> str:
    assert res.returncode == code, res.stdout + res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("error:", "interrupted"))]
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "ds"
    cfg = parse_config(CollectConfig(), ["--preset=cpu", "--env.resolution=32", f"--out={out}", "--size=40",
                                         "--progress=false", "--sheet_transitions=0"], COLLECT_PRESETS)
    collect(cfg)
    return out


@pytest.fixture
def copy(dataset, tmp_path) -> Path:
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(dataset, dst)
    return dst


def _train_args(data, out, *extra):
    return ["recipes/train.py", f"--dataset={data}", f"--out={out}", "--progress=false", "--threads=1", *extra]


def test_a_truncated_or_grown_data_file_is_refused_by_name_and_left_as_it_is(copy, tmp_path):
    pixels = copy / "storage" / "pixels.memmap"
    size = pixels.stat().st_size
    with open(pixels, "r+b") as f:
        f.truncate(100)
    line = _one_line_error(_run(_train_args(copy, tmp_path / "t", "--steps=2")))
    assert f"pixels.memmap has 100 bytes, expected {size}" in line
    assert pixels.stat().st_size == 100  # not padded back
    with open(pixels, "r+b") as f:
        f.truncate(size + 7)
    with pytest.raises(DatasetDamagedError, match=f"has {size + 7} bytes, expected {size}"):
        FoldDataset.open(copy)
    assert not (tmp_path / "t" / "checkpoint.pt").exists()


def test_a_damaged_transition_is_named_and_skipping_it_trains_on_the_rest_without_writing(copy, tmp_path):
    ds = FoldDataset.open(copy)
    per = ds.storage[0]["pixels"].numel()
    victim = 7
    pixels = copy / "storage" / "pixels.memmap"
    with open(pixels, "r+b") as f:
        f.seek(victim * per + 100)
        f.write(os.urandom(16))
    before = _digest(copy)
    line = _one_line_error(_run(_train_args(copy, tmp_path / "t", "--steps=2")))
    assert f"1 of 40 transitions of {copy} fail their checksum: {victim}" in line
    res = _run(_train_args(copy, tmp_path / "t", "--steps=3", "--damaged=skip"))
    assert res.returncode == 0, res.stderr
    assert f"leaving out 1 damaged transitions of {copy}: [{victim}]" in res.stderr
    assert _digest(copy) == before  # training read the dataset and wrote nothing into it
    skipped = FoldDataset.open(copy, damaged="skip")
    assert victim not in skipped.usable().tolist() and len(skipped.usable()) == len(FoldDataset.open(copy, damaged="skip").usable())
    check = _run(["recipes/check_dataset.py", f"--dataset={copy}"])
    assert check.returncode == 2 and f"1 damaged transitions: [{victim}]" in check.stderr
    assert "39 of 40 match" in check.stdout


def test_the_healthy_dataset_checks_clean_and_writes_in_a_read_only_open_stay_in_memory(dataset):
    check = _run(["recipes/check_dataset.py", f"--dataset={dataset}"])
    assert check.returncode == 0 and "40 of 40 match" in check.stdout, check.stderr
    before = _digest(dataset)
    ds = FoldDataset.open(dataset)
    ds.storage[:5]["pixels"]  # reading
    view = ds.storage._storage["pixels"]
    view[0] = 0  # copy-on-write: this process's memory only
    with pytest.raises(ValueError, match="read-only"):
        ds.append(ds.storage[:1].clone())
    assert _digest(dataset) == before
    assert not FoldDataset.open(dataset).damaged_transitions()


def test_a_corrupt_metadata_file_is_named(copy):
    (copy / "metadata.json").write_text('{"settings": ')
    with pytest.raises(DatasetDamagedError, match=r"copy/metadata.json cannot be read as a fold dataset's metadata"):
        FoldDataset.open(copy)


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"meta": {"method": "scaled", "grid": {}, "resolution": 32}, "q": Payload()}, evil)
    line = _one_line_error(_run(["recipes/evaluate.py", f"--checkpoint={evil}", f"--out={tmp_path / 'e'}"]))
    assert "could run code on loading; nothing in it was run" in line and "system" in line
    assert not marker.exists()
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(500))
    line = _one_line_error(_run(["recipes/evaluate.py", f"--checkpoint={garbage}", f"--out={tmp_path / 'e'}"]))
    assert f"{garbage} is not a foldrl checkpoint" in line
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="is not a foldrl checkpoint .*no 'meta'"):
        load_checkpoint(tmp_path / "other.pt")


def _wait_for_rows(path: Path, rows: int, proc, timeout=120.0):
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if path.exists() and len(path.read_text().splitlines()) > rows:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise TimeoutError(f"{path} did not reach {rows} rows")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_training_exits_130_and_resumes_with_the_uninterrupted_losses(dataset, tmp_path, sig):
    steps = ["--steps=40", "--checkpoint_every=1000"]  # no periodic checkpoint: the one written on the signal counts
    straight = _run(_train_args(dataset, tmp_path / "straight", *steps))
    assert straight.returncode == 0, straight.stderr
    args = [sys.executable, *_train_args(dataset, tmp_path / "cut", *steps)]
    proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_rows(tmp_path / "cut" / "losses.csv", 5, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    res = subprocess.CompletedProcess(args, proc.returncode, out, err)
    assert "interrupted: " in _one_line_error(res, code=130)
    stopped = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)["step"]
    assert 5 <= stopped < 40
    resumed = _run(_train_args(dataset, tmp_path / "cut", *steps))
    assert resumed.returncode == 0, resumed.stderr
    assert (tmp_path / "cut" / "losses.csv").read_text() == (tmp_path / "straight" / "losses.csv").read_text()


def test_a_training_killed_outright_resumes_from_its_last_checkpoint_with_the_same_losses(dataset, tmp_path):
    steps = ["--steps=30", "--checkpoint_every=5"]
    straight = _run(_train_args(dataset, tmp_path / "straight", *steps))
    assert straight.returncode == 0, straight.stderr
    args = [sys.executable, *_train_args(dataset, tmp_path / "cut", *steps)]
    proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for_rows(tmp_path / "cut" / "losses.csv", 13, proc)  # past the checkpoint of step 10
    proc.kill()
    proc.wait(30)
    kept = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)["step"]
    assert kept % 5 == 0 and 10 <= kept < 30
    resumed = _run(_train_args(dataset, tmp_path / "cut", *steps))
    assert resumed.returncode == 0, resumed.stderr
    assert (tmp_path / "cut" / "losses.csv").read_text() == (tmp_path / "straight" / "losses.csv").read_text()


def _baseline_args(out, *extra):
    return ["recipes/random_baseline.py", "--env.resolution=32", "--eval.trials=5", "--eval.max_folds=4",
            "--eval.goals=small_inward,double_inward,triangle", "--eval.baselines=random", "--eval.progress=false",
            f"--out={out}", *extra]


def test_a_killed_evaluation_continues_after_its_last_finished_trial_with_the_same_results(tmp_path):
    straight = _run(_baseline_args(tmp_path / "straight"))
    assert straight.returncode == 0, straight.stderr
    journal = tmp_path / "cut" / "trials" / "random.jsonl"
    args = [sys.executable, *_baseline_args(tmp_path / "cut")]
    for kill_after in (3, 9):  # journal lines (header + finished trials): killed twice, at recorded points
        proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait_for_rows(journal, kill_after, proc)
        finally:
            proc.kill()
            proc.wait(30)
        assert not (tmp_path / "cut" / "results.csv").exists()
    finished = len(journal.read_text().splitlines()) - 1
    assert 9 <= finished < 15
    rerun = _run(_baseline_args(tmp_path / "cut"))
    assert rerun.returncode == 0, rerun.stderr
    assert (tmp_path / "cut" / "results.csv").read_text() == (tmp_path / "straight" / "results.csv").read_text()
    lines = lambda p: [json.loads(x) for x in p.read_text().splitlines()]  # noqa: E731
    assert lines(journal) == lines(tmp_path / "straight" / "trials" / "random.jsonl")  # each trial once, identical


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("started", ["foreground", "background"])
def test_an_interrupted_evaluation_exits_130_keeping_its_finished_trials(tmp_path, workers, started):
    journal = tmp_path / "e" / "trials" / "random.jsonl"
    # enough trials that the signal lands while many are left (two workers run 300 of them in ~6 s)
    args = [sys.executable, *[a for a in _baseline_args(tmp_path / "e") if not a.startswith("--eval.trials")],
            "--eval.trials=1000", f"--eval.workers={workers}"]
    # a shell's background job starts with SIGINT ignored, and Python then installs no handler for it
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN if started == "background" else signal.default_int_handler)
    try:
        proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    _wait_for_rows(journal, 3, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    line = _one_line_error(subprocess.CompletedProcess(args, proc.returncode, out, err), code=130)
    assert "every finished trial is kept" in line
    assert len(journal.read_text().splitlines()) >= 3


def test_bad_input_is_refused_before_any_work_and_leaves_no_files(tmp_path):
    res = _run(["recipes/collect.py", "--env.resolution=-32", f"--out={tmp_path / 'neg'}", "--size=5"])
    assert "resolution must be an int >= 8 pixels, got -32" in _one_line_error(res)
    assert not (tmp_path / "neg").exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    for recipe, key in (("recipes/collect.py", "--out"), ("recipes/train.py", "--out")):
        res = _run([recipe, f"{key}={a_file / 'sub'}", "--dataset=x"] if recipe.endswith("train.py") else
                   [recipe, f"{key}={a_file / 'sub'}", "--size=5"])
        assert f"{a_file} is a file, not a folder" in _one_line_error(res)
    assert a_file.read_text() == "mine"
    res = _run(["recipes/dqn_scaled.py", "--preset=tiny", "--train.compute=fp16", f"--out={tmp_path / 'p'}",
                f"--collect.out={tmp_path / 'pd'}"])
    assert "compute must be one of" in _one_line_error(res)
    assert not (tmp_path / "pd").exists()  # refused before collecting


def test_wandb_that_cannot_start_leaves_the_run_going_with_a_warning(dataset, tmp_path):
    env = {**ENV, "WANDB_MODE": "online", "WANDB_API_KEY": "", "WANDB_BASE_URL": "http://127.0.0.1:9",
           "FOLDRL_WANDB_TIMEOUT": "20", "HOME": str(tmp_path)}
    res = _run(_train_args(dataset, tmp_path / "t", "--steps=2"), env=env)
    assert res.returncode == 0, res.stderr
    assert "warning: wandb did not start" in res.stderr and "continuing with the csv logger" in res.stderr
    assert len((tmp_path / "t" / "losses.csv").read_text().splitlines()) == 3
    assert (tmp_path / "t" / "logs" / "train_scaled" / "scalars").is_dir()
    res = _run(_train_args(dataset, tmp_path / "t2", "--steps=2"), env={**ENV, "WANDB_MODE": "loud"})
    assert "WANDB_MODE must be one of" in _one_line_error(res)
    res = _run(_train_args(dataset, tmp_path / "t2", "--steps=2", "--logger=mlflow"))
    assert "logger must be one of 'wandb', 'csv', 'tensorboard', '', got 'mlflow'" in _one_line_error(res)
    assert not (tmp_path / "t2").exists()


def test_the_csv_logger_writes_the_training_metrics(dataset, tmp_path):
    res = _run(_train_args(dataset, tmp_path / "t", "--steps=20", "--logger=csv"))
    assert res.returncode == 0, res.stderr
    rows = (tmp_path / "t" / "logs" / "train_scaled" / "scalars" / "train" / "td_loss.csv").read_text().splitlines()
    assert len(rows) == 2  # logged every 10 steps
