"""Sweeps: every YAML validates against wandb's schema; the offline runner runs a small grid end to
end on the analytic env (tiny preset, real processes), resumes after being killed without rerunning
finished runs, and the report command renders the results, failed and missing runs included."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from helpers import ROOT

from foldrl.experiments.sweep_runner import (
    command_line,
    expected_grid,
    load_sweep,
    read_results,
    run_id,
    validate_sweep,
)

SWEEPS = sorted((ROOT / "sweeps").glob("*.yaml"))


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.name)
def test_every_sweep_yaml_validates_against_the_wandb_schema(path):
    config = yaml.safe_load(path.read_text())
    assert validate_sweep(config) == []
    assert config["metric"]["name"] == "success_rate"  # what recipes/experiment.py logs
    assert config["program"] == "recipes/experiment.py" and "${args}" in config["command"]
    # every parameter names a real setting of the program
    from foldrl.experiments.experiment import ExperimentConfig, flat_config

    known = flat_config(ExperimentConfig())
    assert set(config["parameters"]) <= set(known), set(config["parameters"]) - set(known)


def test_the_sweeps_cover_the_comparisons():
    methods = expected_grid(load_sweep(ROOT / "sweeps/methods.yaml"))
    assert sorted(p["method"] for p in methods) == ["grid_oracle", "noscale", "oracle", "random", "scaled"]
    bins = expected_grid(load_sweep(ROOT / "sweeps/bins.yaml"))
    assert len(bins) == 3 * 3 * 2
    assert {p["collect.grid.rotations"] for p in bins} == {4, 8, 16}
    assert {len(str(p["collect.grid.scales"]).split(",")) for p in bins} == {1, 3, 5}
    assert len(expected_grid(load_sweep(ROOT / "sweeps/seeds.yaml"))) == 6


def test_invalid_sweeps_are_refused_with_wandb_s_reasons(tmp_path):
    assert validate_sweep({"method": "gird", "parameters": {"a": {"values": [1]}}, "program": "x.py"})
    assert any("parameters" in v for v in validate_sweep({"method": "grid", "program": "x.py"}))
    assert validate_sweep({"method": "grid", "parameters": {"a": {"min": 1}}, "program": "x.py"})
    bad = tmp_path / "bad.yaml"
    bad.write_text("method: grid\nparameters: {a: {values: [1]}}\n")
    with pytest.raises(ValueError, match="no `program`"):
        load_sweep(bad)


def test_random_and_bayes_expansion_use_wandb_s_logic():
    import sweeps

    config = {"method": "bayes", "metric": {"name": "success_rate", "goal": "maximize"},
              "parameters": {"train.lr": {"min": 1e-5, "max": 1e-3}, "method": {"value": "scaled"}}, "program": "p.py"}
    finished = [sweeps.SweepRun(name=f"r{i}", state="finished", config={"train.lr": {"value": lr}, "method": {"value": "scaled"}},
                                summary_metrics={"success_rate": s}) for i, (lr, s) in enumerate([(1e-5, 0.1), (5e-4, 0.8), (1e-3, 0.5)])]
    proposal = sweeps.next_run(config, finished)
    assert 1e-5 <= proposal.config["train.lr"]["value"] <= 1e-3
    params = {k: v["value"] for k, v in proposal.config.items()}
    cmd = command_line({**config, "command": ["${env}", "${interpreter}", "${program}", "${args}"]}, params, python="py")
    assert cmd[:3] == ["/usr/bin/env", "py", "p.py"] and f"--train.lr={params['train.lr']}" in cmd


def _grid(tmp_path, methods) -> Path:
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump({
        "name": "small", "program": "recipes/experiment.py", "method": "grid",
        "metric": {"name": "success_rate", "goal": "maximize"},
        "parameters": {"method": {"values": methods}, "collect.out": {"value": str(tmp_path / "data")}},
        "command": ["${env}", "${interpreter}", "${program}", "${args}"],
    }, sort_keys=False))
    return path


def _runner(sweep: Path, out: Path, **popen) -> subprocess.Popen:
    # wandb disabled here: this test is about the runner. Two wandb-core services starting at once were
    # seen to hang on this machine; offline logging is tested on one process below.
    extra = "--preset=tiny --train.steps=4 --collect.progress=false --train.progress=false --eval.progress=false"
    return subprocess.Popen(
        [sys.executable, "recipes/sweep.py", f"--sweep={sweep}", f"--out={out}", "--parallel=2", f"--extra={extra}",
         "--progress=false", "--wandb_mode=disabled"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "WANDB_MODE": "offline"}, **popen,
    )


def test_offline_runner_grid_end_to_end_kill_resume_and_report(tmp_path):
    sweep = _grid(tmp_path, ["random", "oracle", "scaled", "bogus"])
    out = tmp_path / "sweep"
    first = _runner(sweep, out, start_new_session=True)
    deadline = time.monotonic() + 400
    while not read_results(out / "results.jsonl"):
        assert first.poll() is None, first.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGKILL)  # the runner and everything it started
    first.wait(30)
    before = read_results(out / "results.jsonl")
    finished_before = {k for k, r in before.items() if r["state"] == "finished"}
    assert 1 <= len(before) < 4

    second = _runner(sweep, out)
    _, err = second.communicate(timeout=600)
    assert second.returncode == 1, err  # one run fails on purpose: method "bogus"
    records = read_results(out / "results.jsonl")
    assert len(records) == 4
    states = {r["params"]["method"]: r["state"] for r in records.values()}
    assert states == {"random": "finished", "oracle": "finished", "scaled": "finished", "bogus": "failed"}
    assert "unknown method 'bogus'" in records[run_id({"method": "bogus", "collect.out": str(tmp_path / "data")})]["error"]
    lines = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    for rid in finished_before:  # a run finished before the kill was neither rerun nor recorded twice
        assert sum(1 for line in lines if line["run"] == rid) == 1
        assert (out / "runs" / f"{rid}.log").read_text().count("$ ") == 1
    for r in records.values():
        if r["state"] == "finished":
            m = r["metrics"]
            assert 0.0 <= m["success_rate"] <= 1.0 and set(m) >= {"success/triangle", "success/small_inward", "iou_curve"}
    rate = {r["params"]["method"]: r["metrics"]["success_rate"] for r in records.values() if r["state"] == "finished"}
    assert rate["oracle"] >= 0.5 and rate["oracle"] >= rate["random"]  # the goal programs mostly reach their goals (32 px)

    # the report, against a sweep that also defines a method never run: it shows as missing
    full = _grid(tmp_path, ["random", "oracle", "scaled", "bogus", "noscale"])
    report = subprocess.run(
        [sys.executable, "recipes/report_sweep.py", f"--results={out / 'results.jsonl'}", f"--sweep={full}", "--paper=true"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert report.returncode == 0, report.stderr
    table = (out / "table.md").read_text()
    assert "| triangle |" in table and "| small_inward |" in table
    assert "oracle (1/1 runs)" in table and "bogus (0/1 runs)" in table and "noscale (0/1 runs)" in table
    row = next(line for line in table.splitlines() if line.startswith("| triangle |")).split("|")[1:-1]
    header = next(line for line in table.splitlines() if line.startswith("| goal |")).split("|")[1:-1]
    cell = dict(zip([h.strip().split(" (")[0] for h in header], [c.strip() for c in row]))
    oracle = next(r for r in records.values() if r["params"]["method"] == "oracle")
    assert cell["oracle"] == f"{oracle['metrics']['success/triangle']}/2"  # the run's own count out of its trials
    assert cell["bogus"] == "failed" and cell["noscale"] == "missing"
    assert "| double_triangle | 1/10 | 0/10 | 0/10 |" in table  # the paper's table beside it
    assert (out / "iou.png").exists() and "missing" in (out / "table.csv").read_text()


def test_experiment_takes_its_settings_from_wandb_config_as_under_a_sweep_agent(tmp_path):
    """``wandb agent`` hands a run its parameters as --key=value and in wandb.config (through
    WANDB_SWEEP_PARAM_PATH); here no command-line value is given, only the agent's file."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"method": {"value": "oracle"}, "eval.trials": {"value": 1},
                                      "eval.goals": {"value": "triangle"}}))
    out = tmp_path / "run"
    run = subprocess.run(
        [sys.executable, "recipes/experiment.py", "--preset=tiny", f"--collect.out={tmp_path / 'data'}", f"--out={out}",
         "--collect.progress=false", "--eval.progress=false"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
        env={**os.environ, "WANDB_MODE": "offline", "WANDB_SWEEP_PARAM_PATH": str(params)},
    )
    assert run.returncode == 0, run.stderr
    result = json.loads((out / "metrics.json").read_text())
    assert result["config"]["method"] == "oracle" and result["config"]["eval.trials"] == 1
    assert result["metrics"]["trials"] == 1 and set(k for k in result["metrics"] if k.startswith("success/")) == {"success/triangle"}
    assert result["metrics"]["train_steps"] == 0  # the oracle trains nothing
    offline = list((out / "wandb").glob("offline-run-*"))
    assert offline and list(offline[0].glob("*.wandb")), "an offline wandb run, uploadable later with wandb sync"
