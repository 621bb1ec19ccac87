"""Result pictures: IoU-over-folds curves (the paper's Fig. 4), rollout GIFs, Q heatmaps."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from foldrl.evaluation.protocol import GoalEvaluation, pad_iou_curves  # noqa: E402

__all__ = ["plot_iou_curves", "save_rollout_gif", "heatmap_overlay", "save_heatmap_figure", "plot_loss_curve"]


def _save(fig, path: str | Path) -> Path:
    """Lay out, write (making the folder) and close a figure."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_iou_curves(methods: dict[str, dict[str, GoalEvaluation]], path: str | Path) -> Path:
    """One panel per goal: mean IoU (and min-max band) against folds made, one line per method."""
    goals = list(dict.fromkeys(g for res in methods.values() for g in res))
    cols = min(4, len(goals))
    rows = int(np.ceil(len(goals) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharey=True)
    styles = [("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"), ((0, (5, 1)), "v"), ((0, (1, 2)), "x")]
    for ax, goal in zip(axes.flat, goals):
        for k, (method, res) in enumerate(methods.items()):
            ev = res.get(goal)
            if ev is None:
                continue
            padded = pad_iou_curves(ev.iou)
            x = np.arange(padded.shape[1])
            line, marker = styles[k % len(styles)]  # identical curves (e.g. one net on two grids) stay visible
            ax.plot(x, padded.mean(0), linestyle=line, marker=marker, markersize=4 - 0.4 * (k % 4), alpha=0.85,
                    label=f"{method} ({ev.success_count}/{len(ev.successes)})")
            ax.fill_between(x, padded.min(0), padded.max(0), alpha=0.15)
        ax.set_title(goal, fontsize=9)
        ax.set_xlabel("folds")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.set_ylim(0, 1)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(goals):]:
        ax.axis("off")
    axes[0, 0].set_ylabel("mask IoU with the goal")
    return _save(fig, path)


def save_rollout_gif(frames: list[np.ndarray], goal: np.ndarray, path: str | Path, seconds_per_frame: float = 0.8) -> Path:
    """Each frame beside the goal image."""
    goal = np.asarray(goal)
    if goal.shape[0] != frames[0].shape[0]:
        factor = frames[0].shape[0] // goal.shape[0]
        goal = np.kron(goal, np.ones((factor, factor, 1), np.uint8))
    gap = np.full((frames[0].shape[0], 6, 3), 255, np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.concatenate([f, gap, goal], axis=1) for f in frames], duration=seconds_per_frame, loop=0)
    return path


def heatmap_overlay(pixels: np.ndarray, heatmap: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """RGB image with a Q heatmap (NaN: not covered) drawn over it."""
    h = np.asarray(heatmap, np.float64)
    valid = np.isfinite(h)
    if valid.any():
        lo, hi = np.nanmin(h), np.nanmax(h)
        norm = (h - lo) / (hi - lo + 1e-12)
    else:
        norm = np.zeros_like(h)
    colour = (plt.get_cmap("inferno")(np.nan_to_num(norm))[..., :3] * 255).astype(np.float64)
    out = pixels.astype(np.float64)
    out[valid] = (1 - alpha) * out[valid] + alpha * colour[valid]
    return out.astype(np.uint8)


def save_heatmap_figure(path: str | Path, pixels: np.ndarray, heatmap: np.ndarray, goal: np.ndarray, action) -> Path:
    """The start, the Q-map of the chosen fold's bin over it (with a colour bar in Q units, the fold
    in degrees and cm, its pick marked) and the goal, side by side."""
    row, col, angle, distance = [float(v) for v in action]
    fig, axes = plt.subplots(1, 3, figsize=(9.6, 3.4))
    axes[0].imshow(pixels)
    axes[0].set_title("start", fontsize=9)
    axes[1].imshow(pixels)
    shown = axes[1].imshow(np.ma.masked_invalid(np.asarray(heatmap, np.float64)), cmap="inferno", alpha=0.7)
    axes[1].plot([col], [row], marker="x", color="cyan", markersize=8, mew=2)
    axes[1].set_title(f"Q of the greedy fold's bin: {np.degrees(angle):.1f} deg, {distance * 100:.1f} cm", fontsize=9)
    fig.colorbar(shown, ax=axes[1], fraction=0.046, pad=0.04, label="Q")
    axes[2].imshow(goal)
    axes[2].set_title("goal", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path)


def plot_loss_curve(losses_csv: str | Path, path: str | Path, window: int = 50) -> Path:
    """A training run's ``losses.csv`` as a picture: the TD loss per step and its running mean (log
    scale), and the mean Q at the taken folds against the mean target."""
    data = np.genfromtxt(losses_csv, delimiter=",", names=True)
    data = np.atleast_1d(data)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 4.8), sharex=True)
    if len(data):
        steps, loss = data["step"], np.maximum(data["loss"], 1e-6)
        top.plot(steps, loss, lw=0.5, alpha=0.35, label="TD loss per step")
        k = min(window, len(loss))
        top.plot(steps[k - 1:], np.convolve(loss, np.ones(k) / k, mode="valid"), lw=1.5, label=f"mean of {k} steps")
        bottom.plot(steps, data["q_taken"], lw=0.6, label="Q at the taken folds")
        bottom.plot(steps, data["target"], lw=0.6, alpha=0.7, label="target")
    top.set_yscale("log")
    top.set_ylabel("Huber loss")
    top.legend(fontsize=7)
    bottom.set_xlabel("training step")
    bottom.set_ylabel("batch mean")
    bottom.legend(fontsize=7)
    return _save(fig, path)
