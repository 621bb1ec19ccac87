"""Record one fold of a goal program on the physical backend as a GIF: wrist camera | overview camera.

    python recipes/record_fold.py                                   # triangle, 200 px wrist camera
    python recipes/record_fold.py --goal=double_triangle --fold=1   # the second fold of that program

Runs the goal's fold program from a flat reset; the chosen fold is recorded frame by frame (every
``every``-th simulated frame, 30 fps simulated), the wrist camera on the left (it rides on the hand,
so it moves with the fold) and an overview camera on the right.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio.v2 as imageio
import numpy as np

from envs import reset_request
from envs.goals import fold_to_action, get_goal
from foldrl.cli import run_recipe
from foldrl.config import ConfigError, parse_config
from foldrl.settings import RecordConfig


def main(argv=None) -> int:
    return run_recipe(lambda: _record(parse_config(RecordConfig(), argv, prog="recipes/record_fold.py")),
                      kept="nothing is kept (the GIF is written at the end)")


def _record(cfg: RecordConfig) -> None:
    program = get_goal(cfg.goal)
    folds = program.for_towel(cfg.env.towel_size)
    if not (0 <= cfg.fold < len(folds)) or cfg.every < 1:
        raise ConfigError(f"--fold must be in [0, {len(folds) - 1}] for {cfg.goal!r} and --every >= 1")
    env = cfg.env.make(overview_resolution=cfg.overview_resolution)
    if not hasattr(env, "start_recording"):
        env.close()
        raise ConfigError(f"backend {cfg.env.backend!r} cannot record frames; use --env.backend=sapien")
    td = env.reset(reset_request("flat"))
    frames = []
    for i, fold in enumerate(folds[: cfg.fold + 1]):
        if i == cfg.fold:
            env.start_recording()
        td["action"] = fold_to_action(env, fold)
        td = env.step(td)["next"]
    frames = env.stop_recording()[:: cfg.every]
    size = cfg.overview_resolution
    pictures = []
    for f in frames + [{"wrist": td["pixels"].numpy(), "overview": env.overview_image()}]:
        wrist = cv2.resize(f["wrist"], (size, size), interpolation=cv2.INTER_NEAREST)
        pictures.append(np.concatenate([wrist, np.full((size, 6, 3), 255, np.uint8), f["overview"]], axis=1))
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    durations = [1000 / 30 * cfg.every] * (len(pictures) - 1) + [1500]
    imageio.mimsave(out, pictures, duration=durations, loop=0)
    print(f"{out}: {len(pictures)} frames of fold {cfg.fold} of {cfg.goal!r} (wrist camera | overview camera)")
    env.close()


if __name__ == "__main__":
    raise SystemExit(main())
