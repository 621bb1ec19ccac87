"""Training throughput of the scaled FCN-DQN step: eager fp32 against channels_last + bf16 autocast,
side by side at 64, 100 and 200 px, and the achieved GFLOP/s against this machine's measured conv peak;
then the step as training runs it: the compute path ``choose_compute("auto")`` picks here, canvases
cropped to the fabric's window (``PixelQ(crop=True)``), on a batch whose samples are half terminal
(as hindsight relabelling with ratio 0.5 makes them), against the reference (eager fp32, whole
canvases, every sample bootstrapped), with the crop's share alone beside it. ``--states=physical``
takes the batch from the committed physical dataset (``datasets/random_sapien_64px_300``, mostly
piles after soft resets; resized to each resolution), ``analytic`` (the default) from random folds
of the analytic env.

    python benchmarks/train_step_speed.py            # 64, 100, 200 px
    python benchmarks/train_step_speed.py --res 64   # one size
    python benchmarks/train_step_speed.py --res 64 --no-bf16   # skip the bf16 column (slow on AVX2-only CPUs)
    python benchmarks/train_step_speed.py --states physical --no-bf16
    python benchmarks/train_step_speed.py --states physical --device cuda   # the CUDA rows beside the CPU's
    python benchmarks/train_step_speed.py --states physical --res 200 --dilation 3   # the wider network's step beside

The last table is the greedy action on the test-time 16 x 5 grid (one state: the flat towel of the
first batch, which fills its canvases, so the crop saves least there) on the path chosen here,
and with ``--device cuda`` on the GPU (bf16 where it supports it).

One step = batch 10: Q at the taken pixel (forward + backward at each sample's own scale) and the
double-DQN target (online argmax over 8 rotations x 3 scales of every next state, target value at
it). FLOPs are counted analytically from the convolutions (2 x MACs; backward as 2 x forward).
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from envs import ResetMode, make_env
from foldrl.agent.action_grid import TEST_GRID, TRAIN_GRID
from foldrl.agent.compute import check_device, choose_compute
from foldrl.agent.models import FoldFCN, check_dilation
from foldrl.agent.objectives import FoldDQNLoss
from foldrl.agent.policies import GreedyFoldPolicy, RandomFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.data.dataset import FoldDataset

PHYSICAL_DATASET = "datasets/random_sapien_64px_300"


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


def batch_for(resolution: int, terminal: int = 0, states: str = "analytic") -> TensorDict:
    """Ten transitions relabelled with the next observation as goal (reward 1), the first ``terminal``
    of them terminal (they skip the greedy search over the next state)."""
    if states == "physical":
        batch = physical_transitions(resolution)
    else:
        env = make_env("ideal", resolution=resolution, seed=0, default_reset=ResetMode.SOFT, max_folds=5)
        batch = env.rollout(10, RandomFoldPolicy(seed=0), break_when_any_done=False)
    batch.set("goal_pixels", batch["next", "pixels"])
    batch.set(("next", "goal_pixels"), batch["next", "pixels"])
    batch.set(("next", "reward"), torch.ones(10, 1))
    done = torch.zeros(10, 1, dtype=torch.bool)
    done[:terminal] = True
    batch.set(("next", "terminated"), done)
    return batch


def physical_transitions(resolution: int) -> TensorDict:
    """Ten transitions of the committed physical dataset (every 30th), images and picks resized from
    64 px to ``resolution`` (the fabric's extent in the image is what the crop depends on)."""
    data = FoldDataset.open(PHYSICAL_DATASET)
    td = data[torch.arange(0, 300, 30)]
    k = resolution / td["pixels"].shape[-2]

    def image(u8):
        x = u8.permute(0, 3, 1, 2).float()
        return F.interpolate(x, size=(resolution, resolution), mode="bilinear", align_corners=False).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)

    def mask(m):
        return F.interpolate(m[:, None].float(), size=(resolution, resolution), mode="nearest")[:, 0] > 0.5

    action = td["action"].clone()
    action[:, :2] = (action[:, :2] + 0.5) * k - 0.5  # pixel centres
    return TensorDict({
        "pixels": image(td["pixels"]), "fabric_mask": mask(td["fabric_mask"]), "action": action,
        "next": {"pixels": image(td["next", "pixels"]), "fabric_mask": mask(td["next", "fabric_mask"])},
    }, batch_size=[10])


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(resolution: int, fast: bool, batch: TensorDict, steps: int, crop: bool = False, device: str = "cpu",
               dilation: int = 1) -> float:
    torch.manual_seed(0)
    loss = FoldDQNLoss(PixelQ(FoldFCN(dilation=dilation), TRAIN_GRID, resolution, fast=fast, crop=crop).to(device))
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)

    def one():
        out = loss(batch.to(device))  # the copy from the CPU is part of a training step
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        float(out["td_loss"])  # training reads the loss every step

    one()  # warm-up
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        one()
    _sync(device)
    return (time.perf_counter() - start) / steps


def time_greedy(resolution: int, fast: bool, state: TensorDict, repeats: int = 3, device: str = "cpu",
                crop: bool = True) -> float:
    """Seconds of one greedy action on the 16 x 5 grid, best of ``repeats``."""
    torch.manual_seed(0)
    policy = GreedyFoldPolicy(PixelQ(FoldFCN(), TEST_GRID, resolution, fast=fast, crop=crop).to(device))
    policy(state.clone())  # warm-up
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        policy(state.clone())
        _sync(device)
        best = min(best, time.perf_counter() - start)
    return best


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
    parser.add_argument("--states", choices=("analytic", "physical"), default="analytic",
                        help="where the batch's states come from (physical: the committed 64 px dataset, resized)")
    parser.add_argument("--device", default="", help="also time the step and the greedy action on this device (e.g. cuda)")
    parser.add_argument("--dilation", type=int, default=1,
                        help="also time the step as trained with the network's last encoder convolution dilated this much")
    args = parser.parse_args()
    try:
        check_dilation(args.dilation)
    except ValueError as err:
        parser.error(str(err))
    if args.device:
        try:
            check_device(args.device)
        except ValueError as err:
            parser.error(str(err))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    peak32, peak16 = conv_peak(False), conv_peak(True)
    print(f"measured 3x3 conv peak: {peak32:.0f} GFLOP/s fp32, {peak16:.0f} GFLOP/s bf16 channels_last\n")
    path = choose_compute("auto")
    print(f"compute path chosen here: {path.name} ({path.reason}); states: {args.states}")
    gpu_path = choose_compute("auto", args.device) if args.device else None
    if gpu_path is not None:
        print(f"on {args.device}: {gpu_path.name} ({gpu_path.reason})")
    print()
    print("| px | eager fp32 s/step | channels_last+bf16 s/step | speed-up | GFLOP/step | fp32 GFLOP/s (% peak) | bf16 GFLOP/s (% peak) |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for res in args.res:
        batch = batch_for(res, states=args.states)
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
        cropped = time_steps(res, False, batch, args.steps, crop=True)
        half = batch_for(res, terminal=5, states=args.states)
        gpu = time_steps(res, gpu_path.fast, half, args.steps, crop=True, device=args.device) if args.device else None
        now = time_steps(res, path.fast, half, args.steps, crop=True)
        wide = time_steps(res, path.fast, half, args.steps, crop=True, dilation=args.dilation) if args.dilation > 1 else None
        rows.append((res, slow, cropped, now, gpu, wide))
    gpu_head = f" {args.device}: {gpu_path.name}, cropped, 5 of 10 terminal | speed-up |" if args.device else ""
    wide_head = f" as trained, dilation {args.dilation} | its cost against dilation 1 |" if args.dilation > 1 else ""
    print(f"\n| px | reference: fp32, whole canvases, all 10 bootstrapped, s/step | fp32, cropped, all bootstrapped | crop speed-up "
          f"| as trained: {path.name}, cropped, 5 of 10 terminal | speed-up |{gpu_head}{wide_head}")
    print("|---|---|---|---|---|---|" + ("---|---|" if args.device else "") + ("---|---|" if args.dilation > 1 else ""))
    for res, ref, cropped, now, gpu, wide in rows:
        gpu_cells = f" {gpu:.3f} | {ref / gpu:.1f}x |" if gpu is not None else ""
        wide_cells = f" {wide:.2f} | {wide / now:.2f}x |" if wide is not None else ""
        print(f"| {res} | {ref:.2f} | {cropped:.2f} | {ref / cropped:.2f}x | {now:.2f} | {ref / now:.2f}x |{gpu_cells}{wide_cells}")
    print(f"\ngreedy action, {TEST_GRID.rotations} x {len(TEST_GRID.scales)} bins, the first state of each batch (a flat towel "
          "for --states analytic):")
    print("| px | fp32, whole canvases, s | as acting: " + path.name + ", cropped, s | speed-up |"
          + (f" {args.device}: {gpu_path.name}, cropped, s | speed-up |" if args.device else ""))
    print("|---|---|---|---|" + ("---|---|" if args.device else ""))
    for res in args.res:
        state = batch_for(res, states=args.states)[:1].select("pixels", "fabric_mask", "goal_pixels")
        ref = time_greedy(res, False, state, crop=False)  # the reference: eager fp32, whole canvases
        now = time_greedy(res, path.fast, state)
        cells = f"| {res} | {ref:.3f} | {now:.3f} | {ref / now:.2f}x |"
        if args.device:
            gpu = time_greedy(res, gpu_path.fast, state, device=args.device)
            cells += f" {gpu:.4f} | {ref / gpu:.0f}x |"
        print(cells, flush=True)


if __name__ == "__main__":
    main()
