"""Which device and compute path run the Q-network: plain fp32, or bf16 autocast in channels_last.

bf16 pays only where the CPU has fast bf16 instructions (AVX-512 BF16, AMX): on an AVX2-only CPU
its convolutions run several times slower than fp32. ``choose_compute("auto")`` therefore decides
per machine: fp32 where torch reports no AVX-512 capability, else a short timing of the paper's
FCN in both paths (about a second), cached per CPU model, torch version and thread count in
``$FOLDRL_CACHE`` (default ``~/.cache/foldrl``). ``"fp32"`` and ``"bf16"`` force a path. On a
CUDA device ``auto`` is bf16 where the GPU supports it (every GPU since Ampere), else fp32.

``check_device`` turns ``cpu``, ``cuda`` or ``cuda:N`` into a ``torch.device``, refusing a CUDA device
this machine does not have before any work starts.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["COMPUTE_CHOICES", "ComputePath", "check_device", "choose_compute"]

COMPUTE_CHOICES = ("auto", "fp32", "bf16")


@dataclass(frozen=True)
class ComputePath:
    name: str  # "fp32" or "bf16"
    reason: str

    @property
    def fast(self) -> bool:
        """True for bf16 autocast in channels_last (``PixelQ(fast=...)``)."""
        return self.name == "bf16"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _time_forward(fast: bool, repeats: int = 3) -> float:
    from foldrl.agent.models import FCNLayers

    torch.manual_seed(0)
    net = FCNLayers().eval()
    x = torch.rand(8, 6, 96, 96) - 0.5
    best = float("inf")
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=fast):
        if fast:
            net = net.to(memory_format=torch.channels_last)
            x = x.contiguous(memory_format=torch.channels_last)
        net(x)  # warm-up: oneDNN picks its kernels
        for _ in range(repeats):
            t = time.perf_counter()
            net(x)
            best = min(best, time.perf_counter() - t)
    return best


def _measure() -> ComputePath:
    capability = torch.backends.cpu.get_cpu_capability()
    if not capability.startswith("AVX512"):
        return ComputePath("fp32", f"CPU capability {capability}: no fast bf16, fp32")
    fp32, bf16 = _time_forward(False), _time_forward(True)
    name = "bf16" if bf16 < 0.9 * fp32 else "fp32"
    return ComputePath(name, f"CPU capability {capability}; FCN forward fp32 {fp32 * 1e3:.0f} ms, bf16 {bf16 * 1e3:.0f} ms: {name}")


def check_device(device: str) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N`` as a ``torch.device``; a CUDA device that torch does not see here
    is an error naming it."""
    text = str(device)
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {text!r}")
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device {text!r}: torch {torch.__version__} sees no CUDA device on this machine")
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"device {text!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return dev


def choose_compute(choice: str = "auto", device: str | torch.device = "cpu") -> ComputePath:
    """The compute path for ``choice`` (``auto``, ``fp32`` or ``bf16``) on ``device``."""
    if choice not in COMPUTE_CHOICES:
        raise ValueError(f"compute must be one of {COMPUTE_CHOICES}, got {choice!r}")
    if choice != "auto":
        return ComputePath(choice, f"forced ({choice})")
    if torch.device(device).type == "cuda":
        if torch.cuda.is_bf16_supported():
            return ComputePath("bf16", f"device {device} ({torch.cuda.get_device_name(device)}) supports bf16: bf16")
        return ComputePath("fp32", f"device {device} ({torch.cuda.get_device_name(device)}) has no bf16: fp32")
    key = f"{_cpu_model()}|torch {torch.__version__}|threads {torch.get_num_threads()}"
    cache = Path(os.environ.get("FOLDRL_CACHE", Path.home() / ".cache" / "foldrl")) / "compute_path.json"
    try:
        known = json.loads(cache.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known.get(key), dict) and known[key].get("name") in ("fp32", "bf16"):
        return ComputePath(known[key]["name"], known[key].get("reason", "") + " (cached)")
    path = _measure()
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        known[key] = {"name": path.name, "reason": path.reason}
        tmp = cache.with_suffix(".tmp")
        tmp.write_text(json.dumps(known, indent=1))
        os.replace(tmp, cache)
    except OSError:
        pass  # an unwritable cache only costs the measurement next time
    return path
