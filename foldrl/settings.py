"""Config dataclasses shared by the recipes (parsed by :mod:`foldrl.config`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs import BACKENDS, FoldEnv, make_env
from envs.camera import CameraModel
from envs.goals import PAPER_GOALS
from foldrl.agent.action_grid import ActionGrid

BASELINES = ("random", "oracle", "grid_oracle")  # evaluated beside the learned policies
CENTRE_BIAS = 4.0  # direction bias of the random policy toward the workspace centre (collection and the baseline)

__all__ = ["AverageConfig", "EnvConfig", "GridConfig", "NetGridConfig", "CollectConfig", "TrainConfig", "EvalConfig", "ExperimentConfig", "COMPARISON", "EXPERIMENT_FIXED",
           "CurveConfig", "EvaluateConfig", "RandomBaselineConfig", "CalibrateConfig", "CheckConfig", "RecordConfig",
           "ReportConfig", "SweepConfig", "BASELINES", "CENTRE_BIAS", "PRESETS", "PRESET_HELP", "stage_presets", "COLLECT_PRESETS",
           "COLLECT_PRESET_HELP"]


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

    def check_workers(self, workers: int, option: str) -> None:
        """Refuse more than one worker process where the backend is one real robot (``option``: the
        command-line flag that asked for them)."""
        if self.backend == "hardware" and workers > 1:
            raise ValueError(f"{option}={workers}: the hardware backend has one robot; use {option}=1")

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
class NetGridConfig(GridConfig):
    """The bins a trained net acts on: each setting left unset is the net's training grid's, so that a
    net trained on other bins is evaluated on its own unless a flag says otherwise."""

    rotations: int = 0  # fold directions, evenly spaced (0: the net's training grid's; the paper: 8, 16 at test time)
    scales: tuple[float, ...] = ()  # image scales, a fold is unit_distance / scale (empty: the net's training grid's)
    unit_distance: float = 0.0  # fold distance at scale 1, in metres (0: the net's training grid's)

    def make_for(self, trained: ActionGrid) -> ActionGrid:
        """These bins, with every unset setting taken from ``trained``."""
        return ActionGrid(rotations=self.rotations or trained.rotations, scales=self.scales or trained.scales,
                          unit_distance=self.unit_distance or trained.unit_distance)


@dataclass
class CollectConfig:
    """``recipes/collect.py``: random folds into an on-disk dataset."""

    env: EnvConfig = field(default_factory=EnvConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    size: int = 300  # transitions (paper: 300, one hour on the real robot)
    out: str = ""  # dataset directory; default data/random_<backend>_<resolution>px
    seed: int = 0  # the random policy and the env
    soft_reset_every: int = 5  # folds between resets
    reset: str = "soft"  # the reset: soft (grasp the centre, lift, drop: the paper's) or flat_jittered (the evaluation's flat start)
    centre_bias: float = CENTRE_BIAS  # direction bias of the random policy toward the workspace centre
    workers: int = 1  # processes running whole episodes, each with its own env (the dataset does not depend on it)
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
        if self.reset != "soft":
            suffix += f"_{self.reset}"
        return f"data/random_{self.env.backend}_{self.env.resolution}px{suffix}"

    def dataset_settings(self) -> dict:
        """What the dataset's contents depend on; a resumed run must match it exactly. The reset is
        named only when it is not the soft reset, so soft-reset datasets and the checkpoints trained
        on them keep their recorded settings."""
        from foldrl.config import config_to_dict

        env = config_to_dict(self.env)
        env.pop("server")  # where the robot is reached does not change what it collects
        settings = {
            "env": env,
            "grid": config_to_dict(self.grid),
            "size": self.size,
            "seed": self.seed,
            "soft_reset_every": self.soft_reset_every,
            "centre_bias": self.centre_bias,
            "policy": "random",
        }
        if self.reset != "soft":
            settings["reset"] = self.reset
        return settings


@dataclass
class TrainConfig:
    dataset: str = ""  # the collected dataset's directory, or several joined by commas (same settings but seed and size; required)
    damaged: str = "stop"  # transitions failing their checksum: stop (refuse the dataset) or skip them
    out: str = "runs/train"  # where the checkpoint, losses.csv and snapshots go; a rerun resumes from it
    method: str = "scaled"  # scaled (the paper's method) or noscale (the ablation)
    steps: int = 20000  # gradient steps (the paper: ~20k, until the early stop)
    batch_size: int = 10  # transitions per step (the paper: 10)
    lr: float = 1e-4  # Adam learning rate (the paper: 1e-4)
    gamma: float = 0.5  # discount (the paper: 0.5)
    her_ratio: float = 0.5  # share of samples whose goal is their next observation (else a random dataset observation)
    her_future: float = 0.0  # share whose goal is an observation 2+ folds later in the same episode (HER's "future"; not the paper's)
    target_update: int = 200  # steps between copies of the online net into the target net
    cql_weight: float = 0.0  # weight of the discrete CQL term on goal-reaching samples (0: the paper's plain DQN)
    cql_temperature: float = 1.0  # of the CQL term's logsumexp (1: TorchRL's DiscreteCQLLoss; small: near a max)
    cql_other_bins: int = 0  # bins beside the taken one whose picks the CQL term also runs over (drawn per sample)
    coverage_power: float = 0.0  # sample transitions in proportion to the share of the flat towel their observation shows, to this power (0: uniformly, the paper)
    early_stop_loss: float = 0.05  # stop once the mean TD loss over the window is below this (0: never; the paper: 0.05)
    early_stop_window: int = 500  # steps the early-stop mean runs over
    augment_rotation_deg: float = 3.0  # random rotation of each sample, up to this (augmentation)
    augment_shift_m: float = 0.005  # random shift of each sample, up to this, in metres
    augment_mirror: bool = False  # also reflect half the samples left to right, fold angle phi -> pi - phi (not the paper's)
    dilation: int = 1  # of the network's last encoder convolution (1: the paper's); d widens the receptive field by 16(d-1) px a side
    checkpoint_every: int = 500  # steps between checkpoints (a kill loses at most these)
    snapshots: tuple[int, ...] = ()  # steps whose policy is also kept, as <out>/snapshots/step_<k>.pt (learning curves)
    seed: int = 0  # network initialisation, sampling, relabelling and augmentation
    compute: str = "auto"  # fp32, bf16 (channels_last + bf16 autocast) or auto: the faster on this machine
    device: str = "cpu"  # cpu, cuda or cuda:N: where the networks train
    threads: int = 0  # torch threads (0: leave as is)
    progress: bool = True  # show a progress bar
    logger: str = "wandb"  # TorchRL logger for the metrics: wandb (offline unless WANDB_MODE says otherwise), csv, tensorboard or none ("")
    wandb_project: str = "foldrl"  # wandb project (logger wandb)


@dataclass
class EvalConfig:
    trials: int = 10  # trials per goal (the paper: 10)
    max_folds: int = 5  # folds per trial at most; a trial stops at success
    goals: tuple[str, ...] = ()  # empty: every goal of the library; paper: the paper's six
    baselines: tuple[str, ...] = BASELINES  # evaluated beside the policy: random, oracle, grid_oracle (empty: none)
    seed: int = 0  # the trials' jittered starts and the random baseline, seeded per trial (the final tables use 0)
    progress: bool = True  # show progress bars
    workers: int = 1  # processes running whole trials, each with its own env (the results do not depend on it)


@dataclass
class ExperimentConfig:
    """``recipes/experiment.py`` (what the sweeps run) and, with :data:`COMPARISON`,
    ``recipes/dqn_scaled.py`` / ``dqn_noscale.py``: collect, train ``method``, evaluate, report."""

    method: str = "scaled"  # scaled | noscale (trained here) or random | oracle | grid_oracle (baselines)
    collect: CollectConfig = field(default_factory=CollectConfig)  # the dataset; its grid is the training grid
    train: TrainConfig = field(default_factory=TrainConfig)
    test_grid: GridConfig = field(default_factory=lambda: GridConfig(rotations=0))  # the grid the method acts on in evaluation (rotations 0: the training grid)
    fine_grid: bool = False  # also evaluate a scaled net on the paper's test-time grid, 16 rotations x 5 scales
    ablation: bool = False  # also train the other learned method (no-scale beside scaled) on the same dataset
    eval: EvalConfig = field(default_factory=lambda: EvalConfig(baselines=()))
    out: str = ""  # the run's folder; default runs/<method>_<backend>_<resolution>px_<rotations>x<scales>


# The defaults of recipes/dqn_scaled.py and dqn_noscale.py (the paper's comparison): the method on
# the training grid and the 16 x 5 test-time grid, the other method trained on the same data, and
# every baseline. recipes/experiment.py runs the method alone, as the sweeps need.
COMPARISON = {"fine_grid": True, "ablation": True, "eval.baselines": BASELINES}
# Settings the experiment sets itself, not offered on its command line.
EXPERIMENT_FIXED = {
    "train.dataset": "the experiment trains on the dataset at --collect.out",
    "train.out": "the experiment trains into <out>/train (set --out)",
    "train.method": "the experiment trains --method",
}


@dataclass
class CurveConfig:
    """``recipes/learning_curve.py``: evaluate the kept snapshots of training runs."""

    runs: tuple[str, ...] = ()  # training folders (TrainConfig.out) holding snapshots/step_<k>.pt (none: the baselines alone)
    env: EnvConfig = field(default_factory=lambda: EnvConfig(backend="sapien", resolution=64))
    # seed 1: settings and checkpoints are chosen on this curve, the final tables use seed 0
    eval: EvalConfig = field(default_factory=lambda: EvalConfig(
        trials=5, max_folds=4, goals=PAPER_GOALS, seed=1, baselines=()))
    baselines: tuple[str, ...] = ("random", "grid_oracle")  # evaluated once, drawn as levels (on the first run's grid)
    centre_bias: float = CENTRE_BIAS  # of the random baseline
    steps: tuple[int, ...] = ()  # only these snapshot steps (empty: all)
    compute: str = "checkpoint"  # the nets' compute path: checkpoint (the one each trained with), auto, fp32 or bf16
    device: str = "cpu"  # cpu, cuda or cuda:N: where the nets act (the envs stay on the CPU)
    out: str = "runs/learning_curve"


@dataclass
class EvaluateConfig:
    checkpoint: tuple[str, ...] = ()  # the trained net to evaluate (a checkpoint.pt or a snapshot); several: the mean of their Q-maps
    ablation_checkpoint: tuple[str, ...] = ()  # a second net (or several, averaged alike) beside it on its own training grid (e.g. the no-scale one)
    env: EnvConfig = field(default_factory=lambda: EnvConfig(resolution=0))  # resolution 0: the checkpoint's
    grid: NetGridConfig = field(default_factory=NetGridConfig)  # the bins the checkpoint's net acts on (default: its training grid)
    centre_bias: float = CENTRE_BIAS  # direction bias of the random baseline (as in collection)
    test_goals: tuple[str, ...] = ()  # goals the scaled net alone is evaluated on, on --grid and on the 16 x 5 grid
    compute: str = "checkpoint"  # the nets' compute path: checkpoint (the one each trained with), auto, fp32 or bf16
    device: str = "cpu"  # cpu, cuda or cuda:N: where the nets act (the envs stay on the CPU)
    eval: EvalConfig = field(default_factory=EvalConfig)
    out: str = "runs/evaluate"  # results.md / results.csv / iou_curves.png go here


@dataclass
class RandomBaselineConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    centre_bias: float = CENTRE_BIAS  # direction bias of the random baseline (as in collection)
    eval: EvalConfig = field(default_factory=EvalConfig)  # eval.baselines: which of random, oracle, grid_oracle
    out: str = "runs/random_baseline"  # results.md / results.csv / iou_curves.png go here


@dataclass
class CalibrateConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    trials: int = 20
    random_folds: int = 5
    random_trials: int = -1  # random-policy episodes per goal; -1: as many as trials, 0: none
    goals: str = "all"  # "all", "paper" (the six of Table 1) or comma-separated goal names
    seed: int = 0
    out: str = "runs/calibration"
    write_docs: bool = False
    progress: bool = True


@dataclass
class AverageConfig:
    policies: tuple[str, ...] = ()  # snapshots (or checkpoints) of one training run, two or more
    out: str = ""  # the averaged policy's file (a new one: an existing file is never replaced)


@dataclass
class CheckConfig:
    dataset: str = ""  # the dataset's directory (required)


@dataclass
class RecordConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(backend="sapien"))
    goal: str = "triangle"
    fold: int = 0  # which fold of the program (0 = first)
    every: int = 2  # keep every n-th simulated frame
    overview_resolution: int = 320
    out: str = "docs/sapien_fold.gif"


@dataclass
class ReportConfig:
    results: str = ""  # an offline runner's results.jsonl
    wandb: str = ""  # or a wandb sweep, entity/project/sweep_id (needs a login)
    sweep: str = ""  # the sweep YAML (default: sweep.yaml beside results.jsonl), to show missing runs
    out: str = ""  # default: beside results.jsonl
    title: str = ""
    paper: bool = False  # add the paper's Table 1


@dataclass
class SweepConfig:
    sweep: str = ""  # the wandb sweep YAML
    out: str = ""  # default runs/sweeps/<yaml name>
    parallel: int = 1  # runs at a time (their threads share the cores)
    run_cap: int = 0  # random/bayes: how many runs (0: the YAML's run_cap)
    extra: str = ""  # arguments appended to every run's command, e.g. "--preset=tiny --eval.trials=2"
    retry_failed: bool = True  # run failed runs again
    wandb_mode: str = "offline"  # offline | disabled
    progress: bool = True


# The one preset table, in the experiment's keys (collect.*, train.*, eval.*, ...): the experiment
# recipes use it as it is; collection uses its collect.* part.
PRESET_HELP = {
    "paper": "the paper's settings on the analytic env: 200 px, 300 folds, 20k steps (~8 h on a 2-core CPU with bf16)",
    "cpu": "the paper's comparison on the analytic env at 64 px: 300 folds, 1500 steps per method, 10 trials (~20 min)",
    "sapien": "the main job (./run.sh): the committed 300 physical folds, 600 steps with the CQL term, two goals",
    "tiny": "a smoke run of every stage on the analytic env: 40 folds, 20 steps, 2 trials (~30 s)",
}
PRESETS = {
    "paper": {"collect.env.resolution": 200, "collect.size": 300, "train.steps": 20000, "train.early_stop_loss": 0.05,
              "eval.trials": 10},
    # a fixed budget of 1500 steps: on the analytic env the paper's early stop (mean loss < 0.05) fires after
    # ~560 steps, before the policy has learned most goals (measured: 1 goal at 557 steps, 5 at 2000)
    "cpu": {"collect.env.resolution": 64, "train.steps": 1500, "train.early_stop_loss": 0.0, "eval.trials": 10},
    # the main job (./run.sh), sized for a 2-core CPU (< 30 min there): the committed 300-fold physical
    # dataset (complete, so nothing is collected), 600 steps of the scaled FCN-DQN with the CQL term on
    # two threads (the fewest measured at which small inward is 10/10 on three training seeds; 1000 took
    # 33.5 min in all on the slowest CPU), and the two goals it learns first on the learning curve
    # (docs/results/learning_curve_sapien_64px/), 6 trials each beside the random policy and the grid
    # oracle, on two evaluation workers.
    "sapien": {"collect.env.backend": "sapien", "collect.env.resolution": 64, "collect.size": 300,
               "collect.out": "datasets/random_sapien_64px_300", "train.steps": 600, "train.early_stop_loss": 0.0,
               "train.cql_weight": 0.3, "train.cql_temperature": 0.1, "train.cql_other_bins": 3, "train.threads": 2,
               "eval.trials": 6, "eval.max_folds": 4, "eval.goals": ("small_inward", "double_inward"),
               "eval.baselines": ("random", "grid_oracle"), "eval.workers": 2, "fine_grid": False, "ablation": False},
    "tiny": {"collect.env.resolution": 32, "collect.size": 40, "train.steps": 20, "train.checkpoint_every": 10,
             "eval.trials": 2, "eval.max_folds": 2, "eval.goals": ("triangle", "small_inward")},
}




def stage_presets(stage: str) -> tuple[dict, dict]:
    """The presets' settings of one stage (``"collect"``), its prefix removed, with a help line each."""
    presets = {name: {k.removeprefix(stage + "."): v for k, v in values.items() if k.startswith(stage + ".")}
               for name, values in PRESETS.items()}
    presets = {name: values for name, values in presets.items() if values}
    help_lines = {name: f"{PRESET_HELP[name].split(':')[0]}: " + ", ".join(f"{k}={v}" for k, v in values.items())
                  for name, values in presets.items()}
    return presets, help_lines


COLLECT_PRESETS, COLLECT_PRESET_HELP = stage_presets("collect")
