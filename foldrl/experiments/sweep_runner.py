"""A local sweep runner: wandb sweep YAMLs, run without a wandb server (laptop, CI, one machine).

``LocalSweep(yaml, out).run()``:
- **Validation.** The YAML is checked against wandb's sweep schema with the ``sweeps`` package,
  the one wandb's own sweep controller uses.
- **Expansion.** It expands the sweep with ``sweeps.next_run``, the same logic as wandb:
  - grid: every combination once;
  - random: ``run_cap`` draws;
  - bayes: proposals from the finished runs' metric, ``run_cap`` of them.
- **Launching.** Each run is its own process, with the YAML's ``command`` (``${env}``,
  ``${interpreter}``, ``${program}``, ``${args}``, ``${args_no_hyphens}``, ``${args_json}``).
  Every run gets ``WANDB_MODE=offline``, so it can be uploaded later with ``wandb sync``, and its
  own folder ``out/runs/<run id>`` (passed as ``--out=``). ``parallel`` runs go at a time, their
  threads shared out over the cores.
- **Results.** Each run that ends is recorded at once in ``out/results.jsonl``, one JSON line:
  its parameters, state (``finished`` or ``failed``), exit code, the metrics from its
  ``metrics.json``, the seconds it took, and its log file.

The run id is a hash of the run's parameters. Interrupt the runner, or kill it, and run it again:
finished runs are not run again, and the others start over, resuming their own dataset and
checkpoint. Children die with the runner (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

__all__ = ["SweepError", "load_sweep", "validate_sweep", "LocalSweep", "read_results", "run_id", "expected_grid"]


class SweepError(ValueError):
    pass


def _sweeps():
    try:
        import sweeps
    except ImportError:  # pragma: no cover - installed by scripts/setup.sh
        raise SweepError("the `sweeps` package is missing: run scripts/setup.sh (it installs sweeps==0.3.0)") from None
    return sweeps


def validate_sweep(config: Any) -> list[str]:
    """wandb's own schema violations of a sweep config (empty when valid)."""
    if not isinstance(config, dict):
        return [f"a sweep config is a mapping, got {type(config).__name__}"]
    problems = list(_sweeps().schema_violations_from_proposed_config(config))
    if "program" not in config and "command" not in config:
        problems.append("the sweep names no `program` (and no `command`) to run")
    return problems


def load_sweep(path) -> dict:
    path = Path(path)
    try:
        config = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"no sweep file {path}") from None
    except yaml.YAMLError as err:
        raise SweepError(f"{path} is not YAML: {err}") from None
    problems = validate_sweep(config)
    if problems:
        raise SweepError(f"{path} is not a valid wandb sweep:\n  " + "\n  ".join(problems))
    return config


def run_id(params: dict[str, Any]) -> str:
    return "run_" + hashlib.sha1(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:10]


def _fmt(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(_fmt(v) for v in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def command_line(config: dict, params: dict[str, Any], python: str = sys.executable) -> list[str]:
    """The YAML's ``command`` with wandb's macros filled in (wandb's default command without one)."""
    template = config.get("command") or ["${env}", "${interpreter}", "${program}", "${args}"]
    args = [f"--{k}={_fmt(v)}" for k, v in params.items()]
    out: list[str] = []
    for part in template:
        if part == "${env}":
            out.append("/usr/bin/env")
        elif part == "${interpreter}":
            out.append(python)
        elif part == "${program}":
            out.append(str(config["program"]))
        elif part in ("${args}", "${args_no_boolean_flags}"):
            out += args
        elif part == "${args_no_hyphens}":
            out += [a[2:] for a in args]
        elif part == "${args_json}":
            out.append(json.dumps(params))
        elif part.startswith("${"):
            raise SweepError(f"unsupported command macro {part!r} in the sweep's command")
        else:
            out.append(str(part))
    return out


def read_results(path) -> dict[str, dict]:
    """The latest record per run id of a ``results.jsonl`` (a torn last line is ignored)."""
    records: dict[str, dict] = {}
    path = Path(path)
    if not path.exists():
        return records
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        records[record["run"]] = record
    return records


def _sweep_run(sweeps, params: dict, state: str, metrics: dict | None = None):
    return sweeps.SweepRun(name=run_id(params), state=state, config={k: {"value": v} for k, v in params.items()},
                           summary_metrics=metrics or {})


def expected_grid(config: dict) -> list[dict]:
    """Every parameter set of a grid sweep, in wandb's order."""
    sweeps = _sweeps()
    runs, out = [], []
    while True:
        proposal = sweeps.next_run(config, runs)
        if proposal is None:
            return out
        params = {k: v["value"] for k, v in proposal.config.items()}
        out.append(params)
        runs.append(_sweep_run(sweeps, params, "finished"))


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class _Running:
    params: dict
    proc: subprocess.Popen
    out: Path
    log: Path
    started: float


class LocalSweep:
    def __init__(self, sweep_file, out, *, parallel: int = 1, run_cap: int | None = None, extra_args: tuple[str, ...] = (),
                 retry_failed: bool = True, wandb_mode: str = "offline", progress: bool = True) -> None:
        self.config = load_sweep(sweep_file)
        self.sweep_file = Path(sweep_file)
        if parallel < 1:
            raise SweepError(f"parallel must be >= 1, got {parallel!r}")
        self.method = self.config["method"]
        self.run_cap = run_cap if run_cap is not None else self.config.get("run_cap")
        if self.method in ("random", "bayes") and not self.run_cap:
            raise SweepError(f"a {self.method} sweep needs run_cap (in the YAML or --run_cap): it never ends by itself")
        self.out = Path(out)
        self.parallel, self.extra_args = parallel, tuple(extra_args)
        self.retry_failed, self.wandb_mode, self.progress = retry_failed, wandb_mode, progress
        self.results_path = self.out / "results.jsonl"
        self.metric = (self.config.get("metric") or {}).get("name")

    # ------------------------------------------------------------------ bookkeeping
    def _record(self, record: dict) -> None:
        with open(self.results_path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def _proposal(self, sweeps, done: dict[str, dict], running: list[_Running]) -> dict | None:
        # failed runs of earlier invocations are proposed again (retry_failed); those of this one are not
        runs = [_sweep_run(sweeps, r["params"], "finished" if r["state"] == "finished" else "failed", r.get("metrics"))
                for r in done.values() if r["state"] in ("finished", "failed_now") or not self.retry_failed]
        runs += [_sweep_run(sweeps, r.params, "running") for r in running]
        finished = sum(1 for r in done.values() if r["state"] == "finished")
        if self.run_cap and finished + len(running) >= self.run_cap:
            return None
        proposal = sweeps.next_run(self.config, runs)  # None: a grid is done
        return None if proposal is None else {k: v["value"] for k, v in proposal.config.items()}

    def _launch(self, params: dict) -> _Running:
        rid = run_id(params)
        out = self.out / "runs" / rid
        out.mkdir(parents=True, exist_ok=True)
        log = self.out / "runs" / f"{rid}.log"
        cmd = command_line(self.config, params) + list(self.extra_args) + [f"--out={out}"]
        threads = max(1, (os.cpu_count() or 1) // self.parallel)
        env = {**os.environ, "WANDB_MODE": self.wandb_mode, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
        with open(log, "a") as f:
            f.write(f"$ {' '.join(cmd)}\n")
            f.flush()
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent,
                                    cwd=os.getcwd())
        return _Running(params, proc, out, log, time.time())

    def _finish(self, r: _Running) -> dict:
        rc = r.proc.returncode
        metrics, state, error = None, "failed", ""
        metrics_file = r.out / "metrics.json"
        if rc == 0 and metrics_file.exists():
            metrics, state = json.loads(metrics_file.read_text())["metrics"], "finished"
        else:
            tail = r.log.read_text().strip().splitlines()[-5:] if r.log.exists() else []
            error = "\n".join(tail) or f"exit code {rc}"
        record = {"run": run_id(r.params), "params": r.params, "state": state, "exitcode": rc, "metrics": metrics,
                  "seconds": time.time() - r.started, "out": str(r.out), "log": str(r.log), "error": error,
                  "sweep": self.config.get("name", self.sweep_file.stem)}
        self._record(record)
        return record

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict[str, dict]:
        sweeps = _sweeps()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "sweep.yaml").write_text(yaml.safe_dump(self.config, sort_keys=False))
        lock = open(self.out / ".runner.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"another sweep runner is working in {self.out}") from None
        done = read_results(self.results_path)
        skipped = sum(1 for r in done.values() if r["state"] == "finished")
        running: list[_Running] = []
        total = len(expected_grid(self.config)) if self.method == "grid" else self.run_cap
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=skipped, desc=f"sweep {self.config.get('name', '')}".strip(), unit="run",
                   disable=not self.progress)
        exhausted = False
        try:
            while True:
                while not exhausted and len(running) < self.parallel:
                    params = self._proposal(sweeps, done, running)
                    if params is None:
                        exhausted = True
                        break
                    if self.method != "grid" and (run_id(params) in done and done[run_id(params)]["state"] == "finished"):
                        continue
                    running.append(self._launch(params))
                if not running:
                    break
                time.sleep(0.2)
                for r in list(running):
                    if r.proc.poll() is not None:
                        running.remove(r)
                        record = self._finish(r)
                        done[record["run"]] = record
                        bar.update(1)
                        if record["state"] == "failed":
                            bar.write(f"run {record['run']} failed ({record['exitcode']}): {record['error'][-300:]}")
                            done[record["run"]] = {**record, "state": "failed_now"}  # not again in this invocation
        finally:
            bar.close()
            for r in running:  # interrupted: stop the children; they are run again next time
                r.proc.terminate()
            for r in running:
                try:
                    r.proc.wait(30)
                except subprocess.TimeoutExpired:
                    r.proc.kill()
            lock.close()
        return read_results(self.results_path)
