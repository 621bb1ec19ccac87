"""Config dataclasses shared by the recipes (parsed by :mod:`foldrl.config`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs import BACKENDS, FoldEnv, make_env
from envs.camera import CameraModel
from foldrl.action_grid import ActionGrid

__all__ = ["EnvConfig", "GridConfig", "CollectConfig", "COLLECT_PRESETS", "COLLECT_PRESET_HELP"]


@dataclass
class EnvConfig:
    """Which fold env to build and how (the paper's camera and towel by default)."""

    backend: str = "ideal"  # ideal (analytic), sapien (SAPIEN Panda + Newton towel) or hardware (a fold server)
    resolution: int = 200  # image side in pixels (the paper: 200)
    workspace_size: float = 0.33  # metres the image spans (the paper: 0.33)
    towel_size: float = 0.30  # side of the square towel in metres (the paper: 0.30)
    flat_jitter_deg: float = 2.0  # random rotation of a jittered flat start (the evaluation start), up to this
    flat_jitter_m: float = 0.004  # random offset of a jittered flat start, up to this, in metres
    # backend "hardware" only: the fold server's address (the token comes from FOLDRL_SERVER_TOKEN)
    server: str = "tcp://127.0.0.1:5555"

    def check(self) -> None:
        """Refuse settings that no backend can use, before any work starts (building an env costs
        seconds to minutes; a dataset folder would otherwise be created first)."""
        if self.backend not in BACKENDS:
            raise ValueError(f"--env.backend: unknown backend {self.backend!r}; choose from {sorted(BACKENDS)}")
        CameraModel(self.resolution, self.workspace_size)  # raises on a bad resolution or workspace
        if not (0 < self.towel_size < self.workspace_size):
            raise ValueError(f"towel_size must be positive and smaller than workspace_size={self.workspace_size} m, "
                             f"got {self.towel_size!r}")
        if not (self.flat_jitter_deg >= 0 and self.flat_jitter_m >= 0):
            raise ValueError(f"flat jitter must be >= 0, got {self.flat_jitter_deg!r} deg and {self.flat_jitter_m!r} m")

    def make(self, **kwargs) -> FoldEnv:
        if self.backend == "hardware":
            kwargs.setdefault("server", self.server)
        return make_env(
            self.backend,
            resolution=self.resolution,
            workspace_size=self.workspace_size,
            towel_size=self.towel_size,
            flat_jitter_deg=self.flat_jitter_deg,
            flat_jitter_m=self.flat_jitter_m,
            **kwargs,
        )


@dataclass
class GridConfig:
    """Rotation x scale bins (paper, training: 8 x {2, 1, 0.5}, unit fold 13 cm)."""

    rotations: int = 8  # fold directions, evenly spaced (the paper: 8 for training, 16 at test time)
    scales: tuple[float, ...] = (2.0, 1.0, 0.5)  # image scales; a fold is unit_distance / scale
    unit_distance: float = 0.13  # fold distance at scale 1, in metres

    def make(self) -> ActionGrid:
        return ActionGrid(rotations=self.rotations, scales=self.scales, unit_distance=self.unit_distance)


@dataclass
class CollectConfig:
    """``recipes/collect.py``: random folds into an on-disk dataset."""

    env: EnvConfig = field(default_factory=EnvConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    size: int = 300  # transitions (paper: 300, one hour on the real robot)
    out: str = ""  # dataset directory; default data/random_<backend>_<resolution>px
    seed: int = 0  # the random policy and the env
    soft_reset_every: int = 5  # folds between soft resets
    centre_bias: float = 4.0  # direction bias of the random policy toward the workspace centre
    workers: int = 1  # parallel envs (TorchRL ParallelEnv) when > 1
    sheet_transitions: int = 8  # transitions shown in <out>/transitions.png (0: no picture)
    progress: bool = True  # show a progress bar

    def output_dir(self) -> str:
        """``out``, else ``data/random_<backend>_<resolution>px``, with ``_<rotations>x<scales>`` for
        another grid than the paper's (the random policy folds in the grid's bins)."""
        if self.out:
            return self.out
        g = self.grid
        paper = GridConfig()
        suffix = "" if (g.rotations, tuple(g.scales), g.unit_distance) == (paper.rotations, tuple(paper.scales), paper.unit_distance) else (
            f"_{g.rotations}x{'-'.join(f'{s:g}' for s in g.scales)}" + ("" if g.unit_distance == paper.unit_distance else f"_u{g.unit_distance:g}")
        )
        return f"data/random_{self.env.backend}_{self.env.resolution}px{suffix}"

    def dataset_settings(self) -> dict:
        """What the dataset's contents depend on; a resumed run must match it exactly."""
        from foldrl.config import config_to_dict

        env = config_to_dict(self.env)
        env.pop("server")  # where the robot is reached does not change what it collects
        return {
            "env": env,
            "grid": config_to_dict(self.grid),
            "size": self.size,
            "seed": self.seed,
            "soft_reset_every": self.soft_reset_every,
            "centre_bias": self.centre_bias,
            "policy": "random",
        }


COLLECT_PRESET_HELP = {
    "paper": "the paper's dataset: 300 folds at 200 px",
    "cpu": "300 folds at 64 px (the analytic env: ~2 s; the physical backend: ~40 min on a 2-core CPU)",
}
COLLECT_PRESETS = {
    "paper": {"env.resolution": 200, "size": 300},
    "cpu": {"env.resolution": 64},
}
