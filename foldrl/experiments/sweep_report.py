"""Tables and plots from a sweep's results: the offline runner's ``results.jsonl``, or a wandb sweep
through the public API.

- ``table``: the paper-style table: goals as rows, methods as columns, successes out of trials,
  summed over seeds. It comes as Markdown and CSV. A method whose runs all failed shows
  ``failed``; one the sweep defines but that has no result yet shows ``missing``. Nothing is
  dropped silently: the run count is in the header row.
- ``bins.png``: the success rate against the train-time and the test-time bin resolution (when the
  sweep varies them).
- ``iou.png``: the mean IoU after k folds, per method.

A "method" is a run's parameters without its seeds: the ``method`` value, plus the grids when the
sweep varies them (``scaled 4x3 -> 16x5`` is trained on 4 rotations x 3 scales and evaluated on 16 x 5).
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = ["method_label", "load_wandb_sweep", "sweep_tables", "write_sweep_report", "PAPER_TABLE"]

# Lee et al. 2020, Table 1: successes out of 10 per goal on the real robot
PAPER_TABLE = {
    "ours (scaled)": {"small_inward": 10, "double_inward": 10, "four_corners_inward": 10, "triangle": 10,
                      "double_straight": 6, "double_triangle": 1},
    "random": {"small_inward": 1, "double_inward": 0, "four_corners_inward": 0, "triangle": 2,
               "double_straight": 0, "double_triangle": 0},
    "no scale": {"small_inward": 0, "double_inward": 2, "four_corners_inward": 0, "triangle": 0,
                 "double_straight": 0, "double_triangle": 0},
}


def _grid_text(rotations, scales) -> str:
    n = len(str(scales).split(",")) if not isinstance(scales, (list, tuple)) else len(scales)
    return f"{rotations}x{n}"


def method_label(params: dict, varied: set[str]) -> str:
    label = str(params.get("method", "?"))
    train_varied = {"collect.grid.rotations", "collect.grid.scales"} & varied
    test_varied = {"test_grid.rotations", "test_grid.scales"} & varied
    if train_varied or test_varied:
        train = _grid_text(params.get("collect.grid.rotations", 8), params.get("collect.grid.scales", "2,1,0.5"))
        label += f" {train}"
        if int(params.get("test_grid.rotations", 0) or 0):
            label += f" -> {_grid_text(params['test_grid.rotations'], params.get('test_grid.scales', '2,1,0.5'))}"
    others = sorted(k for k in varied - train_varied - test_varied - {"method"} if "seed" not in k)
    for k in others:
        label += f" {k.split('.')[-1]}={params.get(k)}"
    return label


def _varied(records: list[dict], expected: list[dict]) -> set[str]:
    values = defaultdict(set)
    for p in [r["params"] for r in records] + expected:
        for k, v in p.items():
            values[k].add(str(v))
    return {k for k, vs in values.items() if len(vs) > 1}


def load_wandb_sweep(path: str) -> list[dict]:
    """Records like the runner's from a wandb sweep (``entity/project/sweep_id``), via the public API."""
    import wandb

    sweep = wandb.Api().sweep(path)
    records = []
    for run in sweep.runs:
        params = {k: v for k, v in run.config.items() if k in sweep.config.get("parameters", {})}
        summary = dict(run.summary)
        finished = run.state == "finished" and "success_rate" in summary
        records.append({"run": run.id, "params": params, "state": "finished" if finished else run.state,
                        "metrics": summary if finished else None})
    return records


def sweep_tables(records: list[dict], expected: list[dict] | None = None) -> tuple[str, str, dict]:
    """(markdown, csv, per-method aggregates) of the goals x methods table."""
    expected = expected or []
    varied = _varied(records, expected)
    groups: dict[str, dict] = {}
    for p in expected:
        groups.setdefault(method_label(p, varied), {"finished": [], "failed": [], "expected": 0})["expected"] += 1
    for r in records:
        g = groups.setdefault(method_label(r["params"], varied), {"finished": [], "failed": [], "expected": 0})
        (g["finished"] if r["state"] == "finished" and r.get("metrics") else g["failed"]).append(r)
    goals: list[str] = []
    for g in groups.values():
        for r in g["finished"]:
            for k in r["metrics"]:
                if k.startswith("success/") and k[8:] not in goals:
                    goals.append(k[8:])
    methods = list(groups)
    header = ["goal"] + [f"{m} ({len(groups[m]['finished'])}/{max(groups[m]['expected'], len(groups[m]['finished']) + len(groups[m]['failed']))} runs)"
                         for m in methods]
    rows, csv_rows = [], []
    for goal in goals:
        row = [goal]
        for m in methods:
            g = groups[m]
            done = [r for r in g["finished"] if f"success/{goal}" in r["metrics"]]
            if done:
                k = sum(int(r["metrics"][f"success/{goal}"]) for r in done)
                n = sum(int(r["metrics"]["trials"]) for r in done)
                row.append(f"{k}/{n}")
                csv_rows.append([goal, m, k, n, len(done), "finished"])
            else:
                state = "failed" if g["failed"] else "missing"
                row.append(state)
                csv_rows.append([goal, m, "", "", 0, state])
        rows.append(row)
    if not goals:  # nothing finished at all: still one row naming every method's state
        rows.append(["(no finished run)"] + ["failed" if groups[m]["failed"] else "missing" for m in methods])
        csv_rows += [["", m, "", "", 0, "failed" if groups[m]["failed"] else "missing"] for m in methods]
    md = "| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n" + "\n".join("| " + " | ".join(r) + " |" for r in rows)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["goal", "method", "successes", "trials", "runs", "state"])
    writer.writerows(csv_rows)
    return md, buf.getvalue(), groups


def _plot_bins(records: list[dict], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in records if r["state"] == "finished" and r.get("metrics")]
    if not any("collect.grid.rotations" in r["params"] or "test_grid.rotations" in r["params"] for r in done):
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, which in zip(axes, ("train", "test")):
        series = defaultdict(lambda: defaultdict(list))
        for r in done:
            p = r["params"]
            train_rot = int(p.get("collect.grid.rotations", 8))
            train_sc = _grid_text(1, p.get("collect.grid.scales", "2,1,0.5")).split("x")[1]
            test_rot = int(p.get("test_grid.rotations", 0) or 0)
            if which == "train":
                if test_rot:
                    continue  # evaluated on the training grid only
                series[f"{train_sc} scales"][train_rot].append(r["metrics"]["success_rate"])
            else:
                series[f"trained {train_rot}x{train_sc}"][test_rot or train_rot].append(r["metrics"]["success_rate"])
        for name, pts in sorted(series.items()):
            xs = sorted(pts)
            ax.plot(xs, [np.mean(pts[x]) for x in xs], marker="o", label=name)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("rotations at training" if which == "train" else "rotations at test time (training grid where 0)")
        ax.set_title("train-time bins (evaluated on them)" if which == "train" else "test-time bins")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate (mean over goals)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _plot_iou(records: list[dict], varied: set[str], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from foldrl.evaluation.protocol import pad_iou_curves

    curves = defaultdict(list)
    for r in records:
        if r["state"] == "finished" and r.get("metrics") and r["metrics"].get("iou_curve"):
            curves[method_label(r["params"], varied)].append(r["metrics"]["iou_curve"])
    if not curves:
        return False
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, cs in curves.items():
        c = pad_iou_curves(cs).mean(axis=0)  # a run's curve ends where its trials all stopped
        ax.plot(range(len(c)), c, marker="o", label=f"{name} ({len(cs)} runs)")
    ax.set_xticks(range(max(len(c) for cs in curves.values() for c in cs)))
    ax.set_xlabel("folds")
    ax.set_ylabel("IoU with the goal (mean over goals and trials)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def paper_table_markdown() -> str:
    goals = list(PAPER_TABLE["ours (scaled)"])
    cols = list(PAPER_TABLE)
    lines = ["| goal | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    lines += ["| " + g + " | " + " | ".join(f"{PAPER_TABLE[c][g]}/10" for c in cols) + " |" for g in goals]
    return "\n".join(lines)


def write_sweep_report(records: list[dict], out, *, expected: list[dict] | None = None, title: str = "",
                       paper: bool = False) -> str:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md, csv_text, _ = sweep_tables(records, expected)
    (out / "table.csv").write_text(csv_text)
    varied = _varied(records, expected or [])
    parts = [f"# {title}" if title else "", md]
    if _plot_bins(records, out / "bins.png"):
        parts.append("![success rate against the bin resolution](bins.png)")
    if _plot_iou(records, varied, out / "iou.png"):
        parts.append("![IoU over folds per method](iou.png)")
    if paper:
        parts += ["The paper's own table (Lee et al. 2020, Table 1, real robot, successes out of 10):", paper_table_markdown()]
    text = "\n\n".join(p for p in parts if p) + "\n"
    (out / "table.md").write_text(text)
    return text
