"""How far two processes scale on this machine, whatever foldrl runs in them: each kernel timed in
one process alone, then in two processes at once (one thread each), as a ratio of their times.

A ratio near 1.0 means the two cores are independent for that kind of work; near 2.0 means the two
processes share one core's resources (SMT siblings on the host, or a host that time-slices the two
vCPUs) or, for the memory kernel, its bandwidth. The ratios change with the host's load, so they
hint at what two workers can reach rather than bound it: two physical-fold workers have reached
1.91x one worker (`benchmarks/sapien_cloth_speed.py --parallel=2`) on a machine where this script
had measured 1.32 for the scalar kernel.

    python benchmarks/core_scaling.py            # every kernel, ~1 min
    python benchmarks/core_scaling.py --seconds 5

Kernels: ``alu`` (a Python integer loop: one core's scalar units, no memory), ``cache`` (numpy
elementwise work on arrays that fit the L2 cache), ``memory`` (numpy copies of 256 MB: DRAM bandwidth),
``conv`` (torch's 5x5 convolution on 64 px canvases, one thread: the Q-network's work).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _alu(n: int) -> None:
    x = 0
    for i in range(n):
        x = (x * 31 + i) & 0xFFFFFFFF


def _cache(n: int) -> None:
    import numpy as np

    a = np.random.default_rng(0).random(32_768)  # 256 kB
    for _ in range(n):
        a = np.sqrt(a * 1.0001 + 0.5)


def _memory(n: int) -> None:
    import numpy as np

    a = np.ones(32_000_000)  # 256 MB
    b = np.empty_like(a)
    for _ in range(n):
        np.copyto(b, a)


def _conv(n: int) -> None:
    import torch

    torch.set_num_threads(1)
    net = torch.nn.Conv2d(6, 32, 5, stride=2, padding=2)
    x = torch.rand(16, 6, 96, 96)
    with torch.no_grad():
        for _ in range(n):
            net(x)


KERNELS = {"alu": (_alu, 2_000_000), "cache": (_cache, 2_000), "memory": (_memory, 4), "conv": (_conv, 20)}


def _timed(name: str, repeats: int, start, out) -> None:
    fn, n = KERNELS[name]
    fn(max(1, n // 10))  # warm-up: imports, page faults
    start.wait()
    t = time.perf_counter()
    for _ in range(repeats):
        fn(n)
    out.put(time.perf_counter() - t)


def run(name: str, processes: int, repeats: int) -> float:
    """The mean wall time of ``repeats`` calls of the kernel in each of ``processes`` processes at once."""
    ctx = mp.get_context("spawn")
    start, out = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_timed, args=(name, repeats, start, out)) for _ in range(processes)]
    for p in procs:
        p.start()
    times = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(times) / len(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kernels", nargs="*", default=list(KERNELS), choices=list(KERNELS))
    parser.add_argument("--seconds", type=float, default=3.0, help="about how long each timing runs")
    args = parser.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; one thread per process\n")
    print("| kernel | one process, s | each of two at once, s | ratio (1.0: independent cores) | two processes' throughput vs one |")
    print("|---|---|---|---|---|")
    for name in args.kernels:
        probe = run(name, 1, 1)
        repeats = max(1, round(args.seconds / max(probe, 1e-3)))
        one, two = run(name, 1, repeats), run(name, 2, repeats)
        print(f"| {name} | {one:.2f} | {two:.2f} | {two / one:.2f} | {2 * one / two:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
