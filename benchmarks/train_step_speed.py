"""Training throughput of the scaled FCN-DQN step: eager fp32 against channels_last + bf16 autocast,
side by side at 64, 100 and 200 px, and the achieved GFLOP/s against this machine's measured conv peak;
then the step as training runs it: the compute path ``choose_compute("auto")`` picks here, on a batch
whose samples are half terminal (as hindsight relabelling with ratio 0.5 makes them), against the
reference (eager fp32, every sample bootstrapped).

    python benchmarks/train_step_speed.py            # 64, 100, 200 px
    python benchmarks/train_step_speed.py --res 64   # one size
    python benchmarks/train_step_speed.py --res 64 --no-bf16   # skip the bf16 column (slow on AVX2-only CPUs)

One step = batch 10: Q at the taken pixel (forward + backward at each sample's own scale) and the
double-DQN target (online argmax over 8 rotations x 3 scales of every next state, target value at
it). FLOPs are counted analytically from the convolutions (2 x MACs; backward as 2 x forward).
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from envs import ResetMode, make_env
from foldrl.agent.action_grid import TRAIN_GRID
from foldrl.agent.compute import choose_compute
from foldrl.agent.models import FoldFCN
from foldrl.agent.objectives import FoldDQNLoss
from foldrl.agent.policies import RandomFoldPolicy
from foldrl.agent.qfunction import PixelQ


def fcn_macs(size: int, out_channels: int = 1) -> int:
    """Multiply-accumulates of one FoldFCN forward on a size x size input."""
    macs, s = 0, size
    for cin, stride in ((6, 2), (32, 2), (32, 2), (32, 1)):
        s = -(-s // stride)
        macs += s * s * 25 * cin * 32
    for _ in range(2):
        s *= 2
        macs += s * s * 9 * 32 * 32
    s *= 2
    macs += s * s * 32 * out_channels
    return macs


def step_gflop(geo, scales_taken: list[int]) -> float:
    sizes = geo.canvas_sizes
    taken = sum(3 * fcn_macs(sizes[j]) for j in scales_taken)  # forward + backward
    target = len(scales_taken) * (TRAIN_GRID.rotations * sum(fcn_macs(s) for s in sizes))  # online argmax over all bins
    target += sum(fcn_macs(sizes[j]) for j in scales_taken)  # target value at the argmax (approximately one canvas)
    return 2 * (taken + target) / 1e9


def batch_for(resolution: int, terminal: int = 0) -> TensorDict:
    env = make_env("ideal", resolution=resolution, seed=0, default_reset=ResetMode.SOFT, max_folds=5)
    rollout = env.rollout(10, RandomFoldPolicy(seed=0), break_when_any_done=False)
    rollout.set("goal_pixels", rollout["next", "pixels"])
    rollout.set(("next", "goal_pixels"), rollout["next", "pixels"])
    rollout.set(("next", "reward"), torch.ones(10, 1))
    done = torch.zeros(10, 1, dtype=torch.bool)
    done[:terminal] = True  # terminal samples skip the greedy search over the next state
    rollout.set(("next", "terminated"), done)
    return rollout


def time_steps(resolution: int, fast: bool, batch: TensorDict, steps: int) -> float:
    torch.manual_seed(0)
    loss = FoldDQNLoss(PixelQ(FoldFCN(), TRAIN_GRID, resolution, fast=fast))
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)

    def one():
        out = loss(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    one()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        one()
    return (time.perf_counter() - start) / steps


def conv_peak(dtype_fast: bool) -> float:
    x = torch.randn(16, 32, 128, 128)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1)
    flop = 2 * 16 * 128 * 128 * 9 * 32 * 32
    if dtype_fast:
        x, conv = x.contiguous(memory_format=torch.channels_last), conv.to(memory_format=torch.channels_last)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype_fast):
        conv(x)
        start = time.perf_counter()
        for _ in range(5):
            conv(x)
        return flop * 5 / (time.perf_counter() - start) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--res", type=int, nargs="*", default=[64, 100, 200])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--no-bf16", dest="bf16", action="store_false", help="skip the bf16 column")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    peak32, peak16 = conv_peak(False), conv_peak(True)
    print(f"measured 3x3 conv peak: {peak32:.0f} GFLOP/s fp32, {peak16:.0f} GFLOP/s bf16 channels_last\n")
    path = choose_compute("auto")
    print(f"compute path chosen here: {path.name} ({path.reason})\n")
    print("| px | eager fp32 s/step | channels_last+bf16 s/step | speed-up | GFLOP/step | fp32 GFLOP/s (% peak) | bf16 GFLOP/s (% peak) |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for res in args.res:
        batch = batch_for(res)
        geo = PixelQ(FoldFCN(), TRAIN_GRID, res).geometry
        _, scales, *_ = geo.bins_of(batch["action"])
        gflop = step_gflop(geo, scales.tolist())
        slow = time_steps(res, False, batch, args.steps)
        fast = time_steps(res, True, batch, args.steps) if args.bf16 else float("nan")
        print(
            f"| {res} | {slow:.2f} | {fast:.2f} | {slow / fast:.1f}x | {gflop:.1f} | {gflop / slow:.0f} ({gflop / slow / peak32:.0%}) "
            f"| {gflop / fast:.0f} ({gflop / fast / peak16:.0%}) |",
            flush=True,
        )
        rows.append((res, slow, time_steps(res, path.fast, batch_for(res, terminal=5), args.steps)))
    print(f"\n| px | reference: fp32, all 10 bootstrapped, s/step | as trained: {path.name}, 5 of 10 terminal, s/step | speed-up |")
    print("|---|---|---|---|")
    for res, ref, now in rows:
        print(f"| {res} | {ref:.2f} | {now:.2f} | {ref / now:.2f}x |")


if __name__ == "__main__":
    main()
