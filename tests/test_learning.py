import csv
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import HardUpdate

from foldrl.action_grid import TRAIN_GRID
from foldrl.collection import collect
from foldrl.config import parse_config
from foldrl.dataset import FoldDataset
from foldrl.models import FoldFCN
from foldrl.objectives import FoldDQNLoss
from foldrl.qfunction import PixelQ
from foldrl.relabel import HindsightGoals, RandomRigidShift
from foldrl.settings import COLLECT_PRESETS, CollectConfig
from foldrl.training import TrainConfig, load_q, train

os.environ["WANDB_MODE"] = "disabled"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "ds"
    cfg = parse_config(CollectConfig(), ["--preset=cpu", "--env.resolution=32", f"--out={out}", "--size=60", "--progress=false", "--sheet_transitions=0"], COLLECT_PRESETS)
    collect(cfg)
    return FoldDataset.open(out)


def test_hindsight_goals_follow_the_paper_rule(dataset):
    rb = dataset.sampler_buffer(2000)
    rb.append_transform(HindsightGoals(dataset.storage, ratio=0.5, seed=0))
    batch = rb.sample()
    chose_next = batch["her_next_goal"].reshape(-1)
    assert abs(chose_next.float().mean().item() - 0.5) < 0.04
    is_next = (batch["goal_pixels"] == batch["next", "pixels"]).flatten(1).all(1)
    reward = batch["next", "reward"].reshape(-1)
    assert torch.equal(reward == 1.0, is_next)  # reward 1 exactly when the goal is the next observation
    assert (reward[chose_next] == 1).all()
    assert torch.equal(batch["next", "terminated"].reshape(-1), is_next)
    assert torch.equal(batch["goal_pixels"], batch["next", "goal_pixels"])
    # random goals are dataset observations, and most are not the next observation
    assert (reward[~chose_next] == 0).float().mean() > 0.9


def test_augmentation_moves_images_and_pick_together():
    res = 64
    img = torch.zeros(6, res, res, 3, dtype=torch.uint8)
    picks = torch.tensor([[20.0, 40.0], [50.0, 10.0], [32.0, 32.0], [10.0, 12.0], [45.0, 45.0], [30.0, 20.0]])
    for b, (r, c) in enumerate(picks.long().tolist()):
        img[b, r - 1 : r + 2, c - 1 : c + 2] = 255
    action = torch.cat([picks, torch.zeros(6, 1), torch.full((6, 1), 0.13)], 1)
    td = TensorDict({"pixels": img, "goal_pixels": img.clone(), "action": action, "next": {"pixels": img.clone()}}, [6])
    out = RandomRigidShift(max_rotation_deg=10, max_shift_px=3, seed=0)(td)
    for b in range(6):
        heat = out["pixels"][b, ..., 0].float()
        r, c = divmod(int(heat.argmax()), res)
        assert abs(r - float(out["action"][b, 0])) <= 1.5 and abs(c - float(out["action"][b, 1])) <= 1.5
        assert torch.equal(out["pixels"][b], out["goal_pixels"][b]) and torch.equal(out["pixels"][b], out["next", "pixels"][b])
    assert torch.equal(out["action"][:, 2:], action[:, 2:])  # angle and distance stay on their bins


def test_loss_reads_the_taken_pixel_and_targets_use_the_target_network(dataset):
    q = PixelQ(FoldFCN(), TRAIN_GRID, 32)
    loss = FoldDQNLoss(q, gamma=0.5)
    rb = dataset.sampler_buffer(10)
    rb.append_transform(HindsightGoals(dataset.storage, seed=0))
    batch = rb.sample()
    out = loss(batch)
    out["loss"].backward()
    grads = [p.grad for p in loss.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    assert out["used"].item() > 0.5
    # the target parameters are a separate copy that HardUpdate refreshes
    updater = HardUpdate(loss, value_network_update_interval=1)
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(0.1)
    online = loss.value_network_params.flatten_keys()
    target = loss.target_value_network_params.flatten_keys()
    key = next(iter(online.keys()))
    assert not torch.equal(online[key], target[key])
    updater.step()
    assert torch.equal(loss.value_network_params.flatten_keys()[key], loss.target_value_network_params.flatten_keys()[key])
    # terminal transitions: the target is the reward alone
    terminal = batch.clone()
    terminal["next", "terminated"] = torch.ones_like(terminal["next", "terminated"])
    terminal["next", "reward"] = torch.ones_like(terminal["next", "reward"])
    assert loss(terminal)["target"].item() == pytest.approx(1.0)


def _losses(path):
    with open(path / "losses.csv") as f:
        return [(int(r["step"]), r["loss"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize("method", ["scaled", "noscale"])
def test_resume_from_a_checkpoint_continues_with_identical_losses(dataset, tmp_path, method):
    base = dict(dataset=str(dataset.path), method=method, checkpoint_every=5, progress=False, early_stop_window=1000)
    train(TrainConfig(out=str(tmp_path / "straight"), steps=12, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=6, **base))
    # a crashed session leaves rows after its last checkpoint: they are dropped and recomputed
    with open(tmp_path / "resumed" / "losses.csv", "a") as f:
        f.write("7,999\n")
    result = train(TrainConfig(out=str(tmp_path / "resumed"), steps=12, **base))
    assert result.steps == 12
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight")
    q = load_q(tmp_path / "resumed" / "checkpoint.pt")
    assert q.scaled == (method == "scaled") and q.geometry.resolution == 32


def test_checkpoints_from_before_the_fcn_was_a_tensordict_module_still_load_and_resume(dataset, tmp_path):
    base = dict(dataset=str(dataset.path), checkpoint_every=3, progress=False, early_stop_window=1000)
    train(TrainConfig(out=str(tmp_path / "straight"), steps=6, **base))
    train(TrainConfig(out=str(tmp_path / "old"), steps=3, **base))
    path = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    old = lambda sd: {k.replace("net.module.", "net."): v for k, v in sd.items()}  # noqa: E731 -- the former key layout
    state["q"], state["loss_module"] = old(state["q"]), old(state["loss_module"])
    assert any(k.startswith("net.encoder.") for k in state["q"])
    torch.save(state, path)
    q = load_q(path)
    torch.testing.assert_close(q.net.module.head.weight, state["q"]["net.head.weight"])
    train(TrainConfig(out=str(tmp_path / "old"), steps=6, **base))
    assert _losses(tmp_path / "old") == _losses(tmp_path / "straight")


def test_training_refuses_bad_settings(dataset, tmp_path):
    with pytest.raises(ValueError, match="unknown method 'fancy'"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "x"), method="fancy", steps=1, progress=False))
    with pytest.raises(FileNotFoundError, match="no fold dataset"):
        train(TrainConfig(dataset=str(tmp_path / "nothing"), out=str(tmp_path / "y"), steps=1, progress=False))
