"""The device path: a CUDA device is refused up front where there is none; where there is one, the
loss, the greedy choice, training, resume and evaluation on it agree with the CPU's.

The CUDA tests run wherever torch sees a CUDA device and are skipped elsewhere (the 2-core CI machine
has none); the refusals run everywhere that has none.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from foldrl.agent.action_grid import ActionGrid
from foldrl.agent.compute import check_device, choose_compute
from foldrl.agent.models import FoldFCN
from foldrl.agent.objectives import FoldDQNLoss
from foldrl.agent.policies import GreedyFoldPolicy
from foldrl.agent.qfunction import PixelQ
from foldrl.agent.training import TrainConfig, load_q, train
from foldrl.data.dataset import FoldDataset

os.environ["WANDB_MODE"] = "disabled"
ROOT = Path(__file__).resolve().parents[1]
TRAIN_GRID = ActionGrid(rotations=8, scales=(2.0, 1.0, 0.5))
CUDA = torch.cuda.is_available() and torch.cuda.device_count() > 0
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device here")
no_cuda = pytest.mark.skipif(CUDA, reason="this machine has a CUDA device")
DATASET = ROOT / "datasets" / "random_sapien_64px_300"


def _batch() -> "TensorDict":  # noqa: F821
    """Ten physical transitions, half of them terminal, with goals that the non-terminal ones bootstrap on."""
    td = FoldDataset.open(DATASET)[torch.arange(0, 300, 30)]
    td.set("goal_pixels", td["next", "pixels"])
    td.set(("next", "goal_pixels"), td["pixels"])
    td.set(("next", "reward"), torch.zeros(10, 1))
    td.set(("next", "terminated"), (torch.arange(10) % 2 == 0).reshape(10, 1))
    return td


def test_bad_devices_are_named():
    with pytest.raises(ValueError, match="device must be cpu, cuda or cuda:N, got 'gpu'"):
        check_device("gpu")
    assert check_device("cpu") == torch.device("cpu")


@no_cuda
def test_a_cuda_device_is_refused_before_any_work_where_there_is_none(tmp_path):
    with pytest.raises(ValueError, match="device 'cuda': torch .* sees no CUDA device"):
        check_device("cuda")
    with pytest.raises(ValueError, match="sees no CUDA device"):
        train(TrainConfig(dataset=str(DATASET), out=str(tmp_path / "t"), steps=2, device="cuda", progress=False,
                          logger=""))
    assert not (tmp_path / "t").exists()  # nothing written before the settings were checked
    res = subprocess.run([sys.executable, "recipes/train.py", f"--dataset={DATASET}", f"--out={tmp_path / 'r'}",
                          "--device=cuda"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "sees no CUDA device" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match="sees no CUDA device"):
        load_q(ROOT / "pretrained" / "sapien_64px" / "scaled_cql" / "snapshots" / "step_2000.pt", device="cuda")


@needs_cuda
@pytest.mark.parametrize("compute", ["fp32", "bf16"])
def test_the_loss_and_its_gradients_on_cuda_are_the_cpus(compute):
    """A fixed batch of physical transitions on the CUDA device: the loss, targets, taken Q, CQL gap
    and every gradient equal the CPU fp32 ones (fp32: to TF32-free fp32 rounding; bf16: to bf16's)."""
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    td = _batch()
    results = []
    for device, fast in (("cpu", False), ("cuda", compute == "bf16")):
        torch.manual_seed(0)
        loss = FoldDQNLoss(PixelQ(FoldFCN(), TRAIN_GRID, 64, fast=fast).to(device), cql_weight=0.3, cql_temperature=0.1,
                           cql_other_bins=3)
        torch.manual_seed(1)  # the CQL term's other bins, drawn on the CPU generator on both devices
        out = loss(td.to(device))
        out["loss"].backward()
        results.append((out.detach().cpu(), [p.grad.cpu() for p in loss.parameters() if p.grad is not None]))
    (cpu, grads_cpu), (gpu, grads_gpu) = results
    tol = {"rtol": 1e-4, "atol": 1e-5} if compute == "fp32" else {"rtol": 3e-2, "atol": 3e-2}
    for key in ("loss", "td_loss", "target", "q_taken", "cql_gap"):
        torch.testing.assert_close(gpu[key], cpu[key], **tol)
    assert float(cpu["target"]) != 0.0
    assert len(grads_cpu) == len(grads_gpu) > 0
    for gc, gg in zip(grads_cpu, grads_gpu):
        torch.testing.assert_close(gg, gc, rtol=tol["rtol"] * 10, atol=tol["atol"] * 10)


@needs_cuda
def test_greedy_folds_on_cuda_are_the_cpus():
    """The committed physical policy acting on the CUDA device makes the CPU's folds, and its outputs
    come back on the CPU (the env's device)."""
    snapshot = ROOT / "pretrained" / "sapien_64px" / "scaled_cql" / "snapshots" / "step_2000.pt"
    td = _batch().select("pixels", "fabric_mask", "goal_pixels")
    cpu = GreedyFoldPolicy(load_q(snapshot, "fp32"))(td.clone())
    gpu_q = load_q(snapshot, "fp32", device="cuda")
    assert gpu_q.device.type == "cuda"
    gpu = GreedyFoldPolicy(gpu_q, keep_heatmaps=True)(td.clone())
    assert gpu["action"].device.type == "cpu" and gpu["q_heatmap"].device.type == "cpu"
    agree = (gpu["rotation_index"] == cpu["rotation_index"]) & (gpu["scale_index"] == cpu["scale_index"])
    assert float(agree.float().mean()) >= 0.9  # ties within fp32 rounding may fall either way
    torch.testing.assert_close(gpu["q_value"], cpu["q_value"], rtol=1e-3, atol=1e-3)


@needs_cuda
def test_training_on_cuda_resumes_and_records_its_device(tmp_path):
    """bf16 on CUDA by default; a run stopped at step 4 and resumed gives the losses of the run that
    went straight to 8 (to CUDA's reduction order); the checkpoint loads back on the CPU."""
    assert choose_compute("auto", "cuda").name == ("bf16" if torch.cuda.is_bf16_supported() else "fp32")
    common = dict(dataset=str(DATASET), device="cuda", progress=False, logger="", early_stop_loss=0.0, checkpoint_every=2)
    train(TrainConfig(out=str(tmp_path / "straight"), steps=8, **common))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=4, **common))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=8, **common))
    rows = [(tmp_path / name / "losses.csv").read_text().splitlines()[1:] for name in ("straight", "resumed")]
    assert len(rows[0]) == len(rows[1]) == 8
    for a, b in zip(*rows):
        assert abs(float(a.split(",")[1]) - float(b.split(",")[1])) <= 1e-3 + 1e-2 * abs(float(a.split(",")[1]))
    summary = json.loads((tmp_path / "resumed" / "train_summary.json").read_text())
    assert summary["device"].startswith("cuda")
    q = load_q(tmp_path / "resumed" / "checkpoint.pt")
    assert q.device.type == "cpu"
