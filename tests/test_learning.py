import csv
import os
import shutil

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import HardUpdate

from foldrl.agent.action_grid import TRAIN_GRID, GridGeometry
from foldrl.agent.checkpoints import CheckpointError, load_checkpoint
from foldrl.agent.models import FoldFCN
from foldrl.agent.objectives import FoldDQNLoss
from foldrl.agent.qfunction import PixelQ, observation_input
from foldrl.agent.relabel import HindsightGoals, RandomMirror, RandomRigidShift
from foldrl.agent.training import TrainConfig, average_policies, build_q, load_q, train
from foldrl.config import parse_config
from foldrl.data.collection import collect
from foldrl.data.dataset import FoldDataset
from foldrl.settings import COLLECT_PRESETS, CollectConfig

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
    observations = dataset.storage[torch.arange(len(dataset.storage))]["pixels"].flatten(1)
    for goal in batch["goal_pixels"][~chose_next][:200].flatten(1):
        assert (observations == goal).all(dim=1).any()


def test_later_folds_follow_each_episode_to_its_reset_a_skipped_fold_or_a_join(dataset, tmp_path):
    records = dataset.storage[: len(dataset)]
    later, folds = dataset.later_folds(), records["fold_count"].reshape(-1)
    assert later.max() == 4 and (later == 0).sum() >= len(dataset) // 5  # soft resets every 5 folds
    for t in range(len(dataset) - 1):
        continues = bool((records["pixels"][t + 1] == records["next", "pixels"][t]).all()) and folds[t + 1] == folds[t] + 1
        assert later[t] == (later[t + 1] + 1 if continues else 0)
    assert later[-1] == 0
    # a fold left out of training ends its episode: its next observation is not one to aim at
    copy = tmp_path / "copy"
    shutil.copytree(dataset.path, copy)
    victim = int((later == 4).nonzero()[0]) + 2  # the third fold of an episode of five
    per = records["action"][0].numel() * records["action"].element_size()
    with open(copy / "storage" / "action.memmap", "r+b") as f:
        f.seek(victim * per)
        f.write(os.urandom(per))
    damaged = FoldDataset.open(copy, damaged="skip").later_folds()
    assert damaged[victim - 1] == 0 and damaged[victim] == later[victim] and damaged[victim - 2] == 1
    assert torch.equal(damaged[victim + 1 :], later[victim + 1 :])
    # two datasets read as one: records carry their positions in the union, and no episode crosses the join
    shutil.rmtree(copy)
    shutil.copytree(dataset.path, copy)
    union = FoldDataset.open_many(f"{dataset.path},{copy}")
    assert torch.equal(union.storage[: len(union)]["index"].reshape(-1), torch.arange(2 * len(dataset)))
    assert torch.equal(union.later_folds(), torch.cat([later, later]))


def test_future_goals_are_observations_reached_later_in_the_episode(dataset):
    later = dataset.later_folds()
    rb = dataset.sampler_buffer(3000)
    rb.append_transform(HindsightGoals(dataset.storage, ratio=0.25, future=0.5, later=later, seed=0))
    batch = rb.sample()
    chose_next, chose_future = batch["her_next_goal"].reshape(-1), batch["her_future_goal"].reshape(-1)
    usable = dataset.usable()
    where = usable[batch["index"]]  # the buffer's positions -> the dataset's
    share_later = (later[usable] > 0).float().mean().item()
    assert abs(chose_next.float().mean().item() - 0.25) < 0.03
    assert abs(chose_future.float().mean().item() - 0.5 * share_later) < 0.04
    assert not (chose_next & chose_future).any()
    reached = dataset.storage[: len(dataset)]["next", "pixels"].flatten(1)
    ahead = []
    for goal, t in zip(batch["goal_pixels"][chose_future][:300].flatten(1), where[chose_future][:300].tolist()):
        hits = [k for k in (reached == goal).all(dim=1).nonzero().reshape(-1).tolist() if t < k <= t + later[t]]
        assert hits, f"the future goal of transition {t} is no later observation of its episode"
        ahead.append(hits[0] - t)
    assert set(ahead) == {1, 2, 3, 4}  # two to five folds on from the observation
    reward = batch["next", "reward"].reshape(-1)
    is_next = (batch["goal_pixels"] == batch["next", "pixels"]).flatten(1).all(1)
    assert torch.equal(reward == 1, is_next) and torch.equal(batch["next", "terminated"].reshape(-1), is_next)
    assert (reward[chose_next] == 1).all() and (reward[chose_future] == 0).float().mean() > 0.9  # unless a fold changed nothing
    # the rest keep random goals: without future goals the same seed draws the paper's batch
    plain = HindsightGoals(dataset.storage, ratio=0.25, seed=0)
    picked = dataset.storage[usable[:50]]
    with_future = HindsightGoals(dataset.storage, ratio=0.25, future=0.5, later=later, seed=0)(picked.clone())
    paper = plain(picked.clone())
    other = with_future["her_future_goal"].reshape(-1)
    assert other.any() and torch.equal(with_future["goal_pixels"][~other], paper["goal_pixels"][~other])


def test_future_goals_on_one_fold_episodes_are_refused_before_any_output(tmp_path):
    data = tmp_path / "single"
    collect(parse_config(CollectConfig(), ["--preset=cpu", "--env.resolution=32", f"--out={data}", "--size=6",
                                           "--soft_reset_every=1", "--progress=false", "--sheet_transitions=0"], COLLECT_PRESETS))
    with pytest.raises(ValueError, match=f"--her_future=0.25 needs episodes of two or more folds; every episode of {data}"):
        train(TrainConfig(dataset=str(data), out=str(tmp_path / "t"), her_future=0.25, steps=1, progress=False))
    assert not (tmp_path / "t").exists()


def _expected_next_value(online: PixelQ, target: PixelQ, next_td) -> torch.Tensor:
    """``Q_target(s', argmax Q_online(s'))`` per sample, by a plain loop over every bin and fabric
    pixel (0 where s' shows no fabric): the reference the loss is checked against."""
    x = observation_input(next_td["pixels"], next_td["goal_pixels"])
    with online.evaluating():
        maps, valid = online.all_maps(x, next_td["fabric_mask"])
    with target.evaluating():
        target_maps, _ = target.all_maps(x, next_td["fabric_mask"])
    values = []
    for b in range(x.shape[0]):
        best, where = -float("inf"), None
        for j, (m, ok) in enumerate(zip(maps, valid)):
            if ok[b].any():
                v = m[b][ok[b]].max().item()
                if v > best:
                    best = v
                    r, row, col = (m[b] == v).logical_and(ok[b]).nonzero()[0].tolist()
                    where = (j, r, row, col)
        values.append(0.0 if where is None else float(target_maps[where[0]][b, where[1], where[2], where[3]]))
    return torch.tensor(values)


def test_the_double_dqn_target_bootstraps_the_target_net_at_the_online_argmax(dataset):
    """Non-terminal samples with reward 0: y = gamma * Q_target(s', argmax_a' Q_online(s', a'))
    exactly, with online and target networks that differ; y = 0 where s' shows no fabric."""
    torch.manual_seed(3)
    online_net, target_net = FoldFCN(), FoldFCN()
    q = PixelQ(online_net, TRAIN_GRID, 32)
    loss = FoldDQNLoss(q, gamma=0.5)
    with torch.no_grad():  # the target parameters: another network's, known here
        for (key, p) in loss.target_value_network_params.flatten_keys().items():
            p.copy_(dict(target_net.named_parameters())[key.replace("net.", "", 1).replace("_", ".")])
    rb = dataset.sampler_buffer(6)
    rb.append_transform(HindsightGoals(dataset.storage, ratio=0.0, seed=1))
    batch = rb.sample()
    batch["next", "reward"] = torch.zeros_like(batch["next", "reward"])
    batch["next", "terminated"] = torch.zeros_like(batch["next", "terminated"])
    batch["next", "fabric_mask"][0] = False  # sample 0: no fabric in s'
    expected = 0.5 * _expected_next_value(PixelQ(online_net, TRAIN_GRID, 32), PixelQ(target_net, TRAIN_GRID, 32), batch["next"])
    assert expected[0] == 0 and (expected[1:] != 0).all()
    x_next = observation_input(batch["next", "pixels"], batch["next", "goal_pixels"])
    got = 0.5 * loss.next_values(batch["next"], x_next, torch.ones(6, dtype=torch.bool))
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-7)
    assert loss(batch)["target"].item() == pytest.approx(float(expected.mean()), rel=1e-6)
    # the online network's own values at its argmax are not what is bootstrapped
    own = 0.5 * _expected_next_value(PixelQ(online_net, TRAIN_GRID, 32), PixelQ(online_net, TRAIN_GRID, 32), batch["next"])
    assert not torch.allclose(own[1:], expected[1:])


def test_terminal_samples_skip_the_greedy_search_with_the_same_loss(dataset):
    """The greedy argmax runs only where a target bootstraps; loss, targets and gradients equal the
    computation that bootstraps every sample and zeroes the terminal ones afterwards."""
    q = PixelQ(FoldFCN(), TRAIN_GRID, 32)
    loss = FoldDQNLoss(q, gamma=0.5)
    rb = dataset.sampler_buffer(10)
    rb.append_transform(HindsightGoals(dataset.storage, ratio=0.5, seed=4))
    batch = rb.sample()
    terminal = batch["next", "terminated"].reshape(-1)
    assert 0 < int(terminal.sum()) < 10
    x_next = observation_input(batch["next", "pixels"], batch["next", "goal_pixels"])
    with torch.no_grad():
        every = loss.next_values(batch["next"], x_next, torch.ones(10, dtype=torch.bool))
        skipped = loss.next_values(batch["next"], x_next, ~terminal)
    assert (skipped[terminal] == 0).all()
    torch.testing.assert_close(skipped[~terminal], every[~terminal], rtol=1e-6, atol=1e-7)
    reference = batch["next", "reward"].reshape(-1) + 0.5 * torch.where(terminal, 0.0, every)
    out = loss(batch)
    assert out["target"].item() == pytest.approx(float(reference.mean()), rel=1e-6)


@pytest.mark.parametrize("method,temperature,others", [("scaled", 1.0, 0), ("noscale", 1.0, 0), ("scaled", 0.05, 0),
                                                       ("scaled", 0.1, 23), ("noscale", 0.1, 23)])
def test_the_cql_term_is_logsumexp_over_the_taken_bins_fabric_minus_the_taken_value(dataset, method, temperature, others):
    """cql_weight w adds w * mean over goal-reaching samples of (logsumexp over the taken bin's fabric
    pixels and the taken pixel of Q(s, .) - Q(s, a_taken)), checked by a plain loop over the full maps
    (with 23 other bins: over every bin of the 8x3 grid);
    the TD part stays the paper's loss; a negative weight is refused."""
    torch.manual_seed(5)
    q = build_q(method, TRAIN_GRID, 32, fast=False)
    loss = FoldDQNLoss(q, gamma=0.5, cql_weight=0.7, cql_temperature=temperature, cql_other_bins=others)
    plain = FoldDQNLoss(q, gamma=0.5)
    plain.load_state_dict(loss.state_dict())
    rb = dataset.sampler_buffer(10)
    rb.append_transform(HindsightGoals(dataset.storage, ratio=0.5, seed=4))
    batch = rb.sample()
    reached = batch["next", "terminated"].reshape(-1)
    rot, scale, row, col, inside = q.geometry.bins_of(batch["action"])
    use = reached & inside
    assert 0 < int(use.sum()) < 10
    x = observation_input(batch["pixels"], batch["goal_pixels"])
    with q.evaluating():
        maps, valid = q.all_maps(x, batch["fabric_mask"], crop=False)  # whole maps: a towel out of view has no window
    gaps = []
    for b in use.nonzero().reshape(-1).tolist():
        m = maps[scale[b]][b, rot[b]]
        ok = [v[b].clone() for v in valid]  # every bin's fabric pixels, the taken pixel counted once
        ok[scale[b]][rot[b], row[b], col[b]] = False
        pool = [m[ok[scale[b]][rot[b]]], m[row[b], col[b]][None]]
        if others:  # 23 others: every bin of the grid
            pool = [torch.cat([maps[j][b][ok[j]] for j in range(3)]), m[row[b], col[b]][None]]
        gaps.append(temperature * torch.logsumexp(torch.cat(pool) / temperature, 0) - m[row[b], col[b]])
    expected = torch.stack(gaps).mean()
    out, ref = loss(batch), plain(batch)
    assert out["cql_gap"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert out["td_loss"].item() == pytest.approx(ref["loss"].item(), rel=1e-6)
    assert out["loss"].item() == pytest.approx(ref["loss"].item() + 0.7 * expected.item(), rel=1e-5)
    with pytest.raises(ValueError, match="cql_weight must be >= 0, got -1"):
        FoldDQNLoss(q, cql_weight=-1.0)
    with pytest.raises(ValueError, match="cql_temperature must be > 0, got 0"):
        FoldDQNLoss(q, cql_weight=1.0, cql_temperature=0.0)
    with pytest.raises(ValueError, match=r"cql_other_bins must be in \[0, 23\] for a 8x3 grid, got 24"):
        FoldDQNLoss(q, cql_weight=1.0, cql_other_bins=24)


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


def test_a_mirrored_sample_is_the_taken_folds_canvas_reflected_across_the_fold(dataset):
    """Reflecting a sample left to right (phi -> pi - phi) gives, in the taken bin's canvas, the
    original canvas reflected across the fold's line: the fold's own direction and distance are kept,
    the pick's canvas pixel moves to the reflected row, and the goal, next observation and masks
    move with the observation."""
    batch = dataset.storage[:12].clone()
    batch.set("goal_pixels", batch["next", "pixels"].clone())
    geometry = GridGeometry(TRAIN_GRID, 32, scaled=True)
    mirrored = RandomMirror(TRAIN_GRID.rotations, p=1.0, seed=0)(batch.clone())
    rot, scale = geometry.bins_of(batch["action"])[:2]
    rot_m, scale_m = geometry.bins_of(mirrored["action"])[:2]
    assert torch.equal(scale_m, scale) and torch.equal(rot_m, torch.remainder(4 - rot, 8))
    assert torch.equal(mirrored["rotation_index"].reshape(-1), rot_m)
    row_t, col_t = geometry.to_transformed(batch["action"][:, 0], batch["action"][:, 1], rot, scale)
    row_m, col_m = geometry.to_transformed(mirrored["action"][:, 0], mirrored["action"][:, 1], rot_m, scale)
    sizes = torch.tensor(geometry.canvas_sizes, dtype=torch.float64)[scale]
    assert torch.allclose(col_m, col_t, atol=1e-4) and torch.allclose(row_m, sizes - 1 - row_t, atol=1e-4)
    for key in ("pixels", ("next", "pixels"), "goal_pixels", "fabric_mask", ("next", "fabric_mask")):
        assert torch.equal(mirrored[key], batch[key].flip(2))
    for b in range(12):
        j = int(scale[b])
        image = batch["pixels"][b : b + 1].permute(0, 3, 1, 2).float()
        canvas = geometry.warp(image, rot[b : b + 1], j)
        canvas_m = geometry.warp(mirrored["pixels"][b : b + 1].permute(0, 3, 1, 2).float(), rot_m[b : b + 1], j)
        assert (canvas_m - canvas.flip(2)).abs().max() < 1e-2
    unchanged = RandomMirror(TRAIN_GRID.rotations, p=0.0, seed=0)(batch.clone())
    assert torch.equal(unchanged["action"], batch["action"]) and torch.equal(unchanged["pixels"], batch["pixels"])
    with pytest.raises(ValueError, match="even number of rotation bins .*got 5"):
        RandomMirror(5)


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


def test_training_on_two_datasets_draws_from_both_and_resumes_exactly(dataset, tmp_path):
    out = tmp_path / "more"
    cfg = parse_config(CollectConfig(), ["--preset=cpu", "--env.resolution=32", f"--out={out}", "--size=20", "--seed=1",
                                         "--progress=false", "--sheet_transitions=0"], COLLECT_PRESETS)
    collect(cfg)
    both = f"{dataset.path},{out}"
    base = dict(dataset=both, checkpoint_every=4, progress=False, early_stop_window=1000)
    train(TrainConfig(out=str(tmp_path / "straight"), steps=10, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=4, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=10, **base))
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight")
    alone = train(TrainConfig(out=str(tmp_path / "alone"), steps=10, **{**base, "dataset": str(dataset.path)}))
    assert alone.steps == 10 and _losses(tmp_path / "alone") != _losses(tmp_path / "straight")
    meta = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")["meta"]
    assert meta["dataset"] == both and meta["dataset_settings"]["seed"] == [0, 1]
    assert meta["dataset_settings"]["parts"] == [str(dataset.path), str(out)]
    with pytest.raises(ValueError, match="another method or dataset"):  # its checkpoint is not the other data's
        train(TrainConfig(out=str(tmp_path / "straight"), steps=12, **{**base, "dataset": str(dataset.path)}))


@pytest.mark.parametrize("option, default", [({"coverage_power": 1.0}, {"coverage_power": 0.0}),
                                             ({"augment_mirror": True}, {"augment_mirror": False}),
                                             ({"her_future": 0.5}, {"her_future": 0.0})])
def test_weighted_mirrored_or_future_goal_training_resumes_exactly_and_differs_from_the_default(dataset, tmp_path, option, default):
    base = dict(dataset=str(dataset.path), checkpoint_every=3, progress=False, early_stop_window=1000, **option)
    train(TrainConfig(out=str(tmp_path / "straight"), steps=8, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=4, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=8, **base))
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight")
    plain = train(TrainConfig(out=str(tmp_path / "default"), steps=8, **{**base, **default}))
    assert plain.steps == 8 and _losses(tmp_path / "default") != _losses(tmp_path / "straight")
    config = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")["meta"]["config"]
    assert all(config[k] == v for k, v in option.items())


def test_resume_across_a_target_update_inside_the_early_stop_window_is_exact(dataset, tmp_path):
    """Resumed at step 5: the target network was refreshed at step 3 and is again at step 6, and the
    early-stop window (8 steps, a threshold that fires once it is full) is half full. The resumed run
    stops at the same step with the same parameters, target, optimiser state and window, tensor for tensor."""
    base = dict(dataset=str(dataset.path), checkpoint_every=5, progress=False, target_update=3,
                early_stop_window=8, early_stop_loss=1e9, steps=50)
    straight = train(TrainConfig(out=str(tmp_path / "straight"), **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), **{**base, "steps": 5}))
    resumed = train(TrainConfig(out=str(tmp_path / "resumed"), **base))
    assert straight.stopped_early and resumed.stopped_early and straight.steps == resumed.steps == 8
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=True)
    assert a["loss_module"].keys() == b["loss_module"].keys()
    for key in a["loss_module"]:
        assert torch.equal(a["loss_module"][key], b["loss_module"][key]), key
    target = [k for k in a["loss_module"] if "target" in k]
    assert target and any(not torch.equal(a["loss_module"][k], a["loss_module"][k.replace("target_", "")]) for k in target)
    for sa, sb in zip(a["optimiser"]["state"].values(), b["optimiser"]["state"].values()):
        for key in sa:
            assert torch.equal(torch.as_tensor(sa[key]), torch.as_tensor(sb[key])), key
    assert a["recent"] == b["recent"] and a["updater_counter"] == b["updater_counter"] and a["step"] == b["step"] == 8
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight")
    # the same command again trains nothing more; without the early stop it trains on to --steps
    assert train(TrainConfig(out=str(tmp_path / "resumed"), **base)).steps == 8
    longer = train(TrainConfig(out=str(tmp_path / "resumed"), **{**base, "early_stop_loss": 0.0, "steps": 11}))
    assert longer.steps == 11 and not longer.stopped_early and len(_losses(tmp_path / "resumed")) == 11


def test_a_checkpoint_of_another_network_layout_is_refused_by_name(dataset, tmp_path):
    """Parameters named as an older foldrl named them do not load: a one-line error names the file
    and says to retrain, for the policy and for a resumed training run alike."""
    base = dict(dataset=str(dataset.path), checkpoint_every=3, progress=False, early_stop_window=1000)
    train(TrainConfig(out=str(tmp_path / "old"), steps=3, **base))
    path = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    old = lambda sd: {k.replace("net.module.", "net."): v for k, v in sd.items()}  # noqa: E731 -- the former key layout
    state["q"], state["loss_module"] = old(state["q"]), old(state["loss_module"])
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"old/checkpoint.pt: its parameters do not fit this version's network"):
        load_q(path)
    with pytest.raises(CheckpointError, match="train it again"):
        train(TrainConfig(out=str(tmp_path / "old"), steps=6, **base))


def test_a_dilated_network_is_recorded_loaded_as_trained_and_kept_apart(dataset, tmp_path):
    """``--dilation=3`` trains a network whose weights have the paper's shapes, so the checkpoint
    records the dilation: ``load_q`` builds the dilated net (its maps are the trained net's, not those
    of the same weights undilated), the run resumes loss for loss, and a resume or an average with
    another dilation is refused by value."""
    base = dict(dataset=str(dataset.path), checkpoint_every=3, progress=False, early_stop_window=1000,
                snapshots=(3, 6), compute="fp32")
    train(TrainConfig(out=str(tmp_path / "straight"), steps=6, dilation=3, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=3, dilation=3, **base))
    train(TrainConfig(out=str(tmp_path / "resumed"), steps=6, dilation=3, **base))
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight")
    plain = train(TrainConfig(out=str(tmp_path / "plain"), steps=6, **base))
    assert plain.steps == 6 and _losses(tmp_path / "plain") != _losses(tmp_path / "straight")
    path = tmp_path / "straight" / "checkpoint.pt"
    assert load_checkpoint(path)["meta"]["network"] == {"dilation": 3}
    q = load_q(path)
    assert q.net.dilation == 3 and q.net.receptive_field == (82, 75)
    td = dataset[torch.arange(4)]
    x = observation_input(td["pixels"], td["next", "pixels"])
    undilated = build_q("scaled", q.grid, q.geometry.resolution, fast=False)
    undilated.load_state_dict(q.state_dict())
    with torch.no_grad():
        maps, valid = q.all_maps(x, td["fabric_mask"], crop=False)
        other, _ = undilated.all_maps(x, td["fabric_mask"], crop=False)
    assert not torch.allclose(maps[1][valid[1]], other[1][valid[1]])
    with pytest.raises(ValueError, match=r"holds a network with dilation 3, not --dilation=1"):
        train(TrainConfig(out=str(tmp_path / "straight"), steps=9, **base))
    with pytest.raises(ValueError, match=r"its network \{'dilation': 1\} differs"):
        average_policies([tmp_path / "straight" / "snapshots" / "step_3.pt", tmp_path / "plain" / "snapshots" / "step_6.pt"])
    averaged = average_policies([tmp_path / "straight" / "snapshots" / f"step_{k}.pt" for k in (3, 6)])
    assert averaged["meta"]["network"] == {"dilation": 3}


def test_a_checkpoint_acts_on_the_compute_path_it_trained_with(dataset, tmp_path):
    """``load_q`` keeps the path recorded in the checkpoint (an evaluation gives the same table on a
    CPU whose ``auto`` would choose the other path); a named path overrides it."""
    base = dict(dataset=str(dataset.path), steps=2, checkpoint_every=2, progress=False, early_stop_window=1000)
    for name in ("fp32", "bf16"):
        train(TrainConfig(out=str(tmp_path / name), compute=name, **base))
        assert load_q(tmp_path / name / "checkpoint.pt").fast is (name == "bf16")
    assert load_q(tmp_path / "bf16" / "checkpoint.pt", "fp32").fast is False
    with pytest.raises(ValueError, match="compute must be one of .*got 'fp16'"):
        load_q(tmp_path / "fp32" / "checkpoint.pt", "fp16")


def test_training_refuses_bad_settings(dataset, tmp_path):
    with pytest.raises(ValueError, match="unknown method 'fancy'"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "x"), method="fancy", steps=1, progress=False))
    with pytest.raises(ValueError, match="compute must be one of .*got 'fp16'"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "z"), compute="fp16", steps=1, progress=False))
    assert not (tmp_path / "z").exists()
    with pytest.raises(ValueError, match=r"cql_other_bins must be in \[0, 23\] for the dataset's 8x3 grid, got 24"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "c"), cql_weight=0.3, cql_other_bins=24, steps=1,
                          progress=False))
    with pytest.raises(ValueError, match="cql_weight must be >= 0 and cql_temperature > 0, got 0.3 and -1"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "c"), cql_weight=0.3, cql_temperature=-1.0, steps=1,
                          progress=False))
    assert not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="dilation must be a whole number >= 1, got 0"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "d"), dilation=0, steps=1, progress=False))
    assert not (tmp_path / "d").exists()
    with pytest.raises(ValueError, match="her_ratio and her_future must be shares in .* summing to at most 1, got 0.7 and 0.5"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "h"), her_ratio=0.7, her_future=0.5, steps=1,
                          progress=False))
    assert not (tmp_path / "h").exists()
    with pytest.raises(ValueError, match="coverage_power must be a finite number >= 0, got -0.5"):
        train(TrainConfig(dataset=str(dataset.path), out=str(tmp_path / "w"), coverage_power=-0.5, steps=1, progress=False))
    assert not (tmp_path / "w").exists()
    with pytest.raises(FileNotFoundError, match="no fold dataset"):
        train(TrainConfig(dataset=str(tmp_path / "nothing"), out=str(tmp_path / "y"), steps=1, progress=False))
