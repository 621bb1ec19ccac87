"""Result pictures: IoU-over-folds curves (the paper's Fig. 4), rollout GIFs, Q heatmaps."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from foldrl.evaluation import GoalEvaluation, pad_iou_curves  # noqa: E402

__all__ = ["plot_iou_curves", "save_rollout_gif", "heatmap_overlay"]


def plot_iou_curves(methods: dict[str, dict[str, GoalEvaluation]], path: str | Path) -> Path:
    """One panel per goal: mean IoU (and min-max band) against folds made, one line per method."""
    goals = list(dict.fromkeys(g for res in methods.values() for g in res))
    cols = min(4, len(goals))
    rows = int(np.ceil(len(goals) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharey=True)
    for ax, goal in zip(axes.flat, goals):
        for method, res in methods.items():
            ev = res.get(goal)
            if ev is None:
                continue
            padded = pad_iou_curves(ev.iou)
            x = np.arange(padded.shape[1])
            ax.plot(x, padded.mean(0), label=f"{method} ({ev.success_count}/{len(ev.successes)})")
            ax.fill_between(x, padded.min(0), padded.max(0), alpha=0.15)
        ax.set_title(goal, fontsize=9)
        ax.set_xlabel("folds")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(goals):]:
        ax.axis("off")
    axes[0, 0].set_ylabel("mask IoU with the goal")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
