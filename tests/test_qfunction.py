import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential

from envs import FoldStatus, ResetMode
from foldrl.agent.action_grid import TEST_GRID, TRAIN_GRID
from foldrl.agent.models import FCNLayers, FoldFCN
from foldrl.agent.policies import GreedyFoldPolicy
from foldrl.agent.qfunction import PixelQ, argmax_bins, observation_input

torch.manual_seed(0)


@pytest.mark.parametrize("size", [33, 64, 100])
def test_fcn_keeps_the_input_resolution(size):
    net = FoldFCN(out_channels=3)
    out = net(TensorDict({"q_input": torch.randn(2, 6, size, size)}, batch_size=[2]))["q_heatmaps"]
    assert out.shape == (2, 3, size, size)
    assert sum(p.numel() for p in net.parameters()) == (6 * 32 * 25 + 32) + 3 * (32 * 32 * 25 + 32) + 2 * (32 * 32 * 9 + 32) + (32 * 3 + 3)


# An output pixel of the FCN reads input pixels up to 50 px away (FCNLayers().receptive_field, checked
# below); comparisons keep this far from every edge, rounded up to the stride.
_REACH = 56


@pytest.mark.parametrize("fast", [False, True])
def test_projecting_before_the_last_upsampling_gives_the_paper_order_maps(fast):
    """The forward pass projects the 32 features to the heatmap before the last x2 upsampling (the
    cheaper order); the maps are those of upsampling the features first and projecting after, on the
    fp32 path and under bf16 autocast (whose head runs in fp32 either way). The head's bias is set so
    that the sum of the bilinear weights matters."""
    torch.manual_seed(3)
    net = FCNLayers(out_channels=2).eval()
    with torch.no_grad():
        net.head.bias.fill_(0.7)
    x = torch.rand(3, 6, 184, 187) - 0.5

    def paper_order(x):
        h, w = x.shape[-2:]
        x = torch.nn.functional.pad(x, (0, -w % 8, 0, -h % 8), mode="replicate")
        for conv in net.encoder:
            x = torch.relu(conv(x))
        for conv in net.decoder:
            x = torch.relu(conv(torch.nn.functional.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)))
        with torch.autocast("cpu", enabled=False):
            x = torch.nn.functional.interpolate(x.float(), scale_factor=2.0, mode="bilinear", align_corners=False)
            return net.head(x)[..., :h, :w]

    if fast:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=fast):
        out, ref = net(x), paper_order(x)
    assert out.dtype == ref.dtype == torch.float32 and out.shape == (3, 2, 184, 187)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("size", [184, 187])
def test_shifting_the_content_by_8_px_shifts_the_map_by_exactly_8_px(size):
    """The heatmaps are aligned with the image everywhere, not stretched toward one side: a shift by
    the network's stride moves the map by the same amount, also on inputs that are no multiple of 8."""
    torch.manual_seed(1)
    net = FCNLayers().eval()
    x = torch.rand(1, 6, size, size) - 0.5
    with torch.no_grad():
        out = net(x)[0, 0]
        moved = net(torch.roll(x, shifts=(8, 8), dims=(2, 3)))[0, 0]
    inner = slice(_REACH, size - _REACH - 8)
    shifted = slice(_REACH + 8, size - _REACH)
    torch.testing.assert_close(moved[shifted, shifted], out[inner, inner], rtol=0, atol=1e-5)


def test_a_canvas_padded_further_gives_the_same_values_on_its_own_pixels():
    """A 91 px input (the diagonal of 64 px) and the same content padded to 96 or 128 px give the same
    heatmap on the 91 px image away from the padded edge: the map is cropped, never resized."""
    torch.manual_seed(2)
    net = FCNLayers().eval()
    x = torch.rand(1, 6, 91, 91) - 0.5
    with torch.no_grad():
        out = net(x)[0, 0]
        for size in (96, 128):
            padded = torch.nn.functional.pad(x, (0, size - 91, 0, size - 91), mode="replicate")
            far = slice(0, 96 - _REACH)
            torch.testing.assert_close(net(padded)[0, 0][far, far], out[far, far], rtol=0, atol=1e-5)


def test_the_8x3_bins_of_the_16x5_grid_give_the_8x3_maps_and_the_new_bins_decode_to_their_folds(env):
    """An 8x3-trained network on the 16x5 test-time grid: every second rotation and the scales 2, 1, 0.5
    give the training grid's maps (to float rounding); the new bins are 22.5 deg turns and 8.67 / 19.5 cm folds,
    which the env executes."""
    res = env.camera.resolution
    q8 = PixelQ(FoldFCN(), TRAIN_GRID, res)
    q16 = q8.with_grid(TEST_GRID)
    td = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.FLAT))}, []))
    x = observation_input(td["pixels"][None], td["pixels"][None].flip(1))
    mask = td["fabric_mask"][None]
    with q8.evaluating():
        maps8, valid8 = q8.all_maps(x, mask)
        maps16, valid16 = q16.all_maps(x, mask)
    for j8, j16 in enumerate((0, 2, 4)):  # scales 2, 1, 0.5
        assert q16.geometry.canvas(j16) == q8.geometry.canvas(j8)
        # the same canvases through the same network; only the batch size differs (16 rotations against 8),
        # which can change the convolution kernels' summation order
        torch.testing.assert_close(maps16[j16][:, ::2], maps8[j8], rtol=1e-5, atol=1e-6)
        assert torch.equal(valid16[j16][:, ::2], valid8[j8])
    geo = q16.geometry
    centre = torch.tensor([geo.canvas(1) // 2]), torch.tensor([geo.canvas(3) // 2])
    new_bins = [(1, 1, centre[0]), (3, 3, centre[1])]  # (rotation, scale, canvas pixel)
    for rot, scale, c in new_bins:
        action = geo.action_of(torch.tensor([rot]), torch.tensor([scale]), c, c)[0]
        assert float(action[2]) == pytest.approx(math.radians(22.5 * rot), abs=1e-6)
        assert float(action[3]) == pytest.approx((0.13 / 1.5, 0.195)[scale == 3], abs=1e-6)
        td = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.FLAT))}, []))
        before = td["fabric_mask"].clone()
        td.set("action", action)
        out = env.step(td)["next"]
        assert int(out["fold_status"]) == FoldStatus.OK
        assert int((out["fabric_mask"] != before).sum()) > 20  # the towel did fold


@pytest.mark.parametrize("scaled", [True, False])
def test_values_at_reads_the_same_pixel_as_all_maps(scaled):
    q = PixelQ(FoldFCN(out_channels=1 if scaled else 3), TRAIN_GRID, 32, scaled=scaled)
    x = torch.randn(3, 6, 32, 32)
    mask = torch.ones(3, 32, 32, dtype=torch.bool)
    maps, valid = q.all_maps(x, mask)
    rot, scale = torch.tensor([1, 7, 3]), torch.tensor([0, 2, 1])
    sizes = q.geometry.canvas_sizes
    row = torch.tensor([sizes[0] // 3, sizes[2] // 2, sizes[1] - 1])
    col = torch.tensor([5, 3, 0])
    got = q.values_at(x, rot, scale, row, col)
    want = torch.stack([maps[int(scale[b])][b, int(rot[b]), int(row[b]), int(col[b])] for b in range(3)])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("rot, scale", [(0, 0), (3, 1), (5, 2), (7, 1)])
def test_a_heatmap_peak_decodes_to_the_right_physical_fold(rot, scale):
    res = 64
    q = PixelQ(FoldFCN(), TRAIN_GRID, res)
    geo = q.geometry
    pick = (27.0, 35.0)  # original pixel
    rt, ct = geo.to_transformed(torch.tensor([pick[0]]), torch.tensor([pick[1]]), torch.tensor([rot]), torch.tensor([scale]))
    maps = [torch.zeros(1, 8, s, s) for s in geo.canvas_sizes]
    valid = [torch.ones_like(m, dtype=torch.bool) for m in maps]
    maps[scale][0, rot, int(round(float(rt))), int(round(float(ct)))] = 5.0
    best = argmax_bins(maps, valid)
    assert (int(best.rot), int(best.scale)) == (rot, scale) and float(best.value) == 5.0
    action = geo.action_of(best.rot, best.scale, best.row, best.col)[0]
    beta = TRAIN_GRID.scales[scale]
    assert abs(float(action[0]) - pick[0]) <= 0.5 / beta * math.sqrt(2) + 1e-5
    assert abs(float(action[1]) - pick[1]) <= 0.5 / beta * math.sqrt(2) + 1e-5
    assert float(action[2]) == pytest.approx(rot * math.pi / 4)
    assert float(action[3]) == pytest.approx(0.13 / beta)
    # an invalid (masked) peak is never chosen
    valid[scale][0, rot] = False
    assert not (int(argmax_bins(maps, valid).rot) == rot and int(argmax_bins(maps, valid).scale) == scale and float(argmax_bins(maps, valid).value) == 5.0)


def test_greedy_policy_acts_on_the_fabric_in_the_env(env):
    policy = GreedyFoldPolicy(PixelQ(FoldFCN(), TRAIN_GRID, env.camera.resolution), keep_heatmaps=True)
    td = env.reset(TensorDict({"reset_mode": torch.tensor(int(ResetMode.SOFT))}, []))
    td = policy(td)
    row, col, angle, dist = td["action"].tolist()
    mask = td["fabric_mask"]
    r, c = round(row), round(col)
    assert mask[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2].any()  # on the fabric, to within a pixel
    assert float(td["q_value"]) == pytest.approx(float(torch.nan_to_num(td["q_heatmap"], nan=-1e9).max()), abs=0.05)
    out = env.step(td)["next"]
    assert int(out["fold_status"]) == FoldStatus.OK


def test_test_time_grid_for_scaled_only():
    q = PixelQ(FoldFCN(), TRAIN_GRID, 32)
    fine = q.with_grid(TEST_GRID)
    maps, _ = fine.all_maps(torch.randn(1, 6, 32, 32), torch.ones(1, 32, 32, dtype=torch.bool))
    assert len(maps) == 5 and maps[0].shape[1] == 16 and fine.net is q.net
    noscale = PixelQ(FoldFCN(out_channels=3), TRAIN_GRID, 32, scaled=False)
    assert noscale.with_grid(TRAIN_GRID.__class__(rotations=16)).grid.rotations == 16
    with pytest.raises(ValueError, match="cannot be evaluated at"):
        noscale.with_grid(TEST_GRID)
    with pytest.raises(ValueError, match="needs a network with 3 output"):
        PixelQ(FoldFCN(), TRAIN_GRID, 32, scaled=False)


def test_bf16_channels_last_keeps_the_argmax():
    net = FoldFCN()
    pix = torch.randint(0, 255, (4, 48, 48, 3), dtype=torch.uint8)
    td = TensorDict({"pixels": pix, "goal_pixels": pix.flip(1), "fabric_mask": torch.ones(4, 48, 48, dtype=torch.bool)}, [4])
    ref, ref_maps = PixelQ(net, TRAIN_GRID, 48).greedy(td)
    fast, fast_maps = PixelQ(net, TRAIN_GRID, 48, fast=True).greedy(td)
    for a, b in zip(ref_maps, fast_maps):
        assert (a - b).abs().max() <= 0.02 * a.abs().max() + 1e-3
    assert (ref.value - fast.value).abs().max() <= 0.02 * ref.value.abs().max() + 1e-3


def test_bf16_maps_of_a_trained_net_do_not_tie_at_the_max():
    """A trained net's Q-values lie near 1, where bf16 steps are 1/128: its maps must come out of an
    fp32 head, or dozens of pixels tie at the max and the pick lands off the fp32 one. On physical
    states with their own results as goals, the bf16 path's best value is unique and its folds are
    the fp32 path's (same bin, pick within 2 px)."""
    from helpers import ROOT

    from foldrl.agent.training import load_q

    snapshot = ROOT / "pretrained" / "sapien_64px" / "scaled_cql" / "snapshots" / "step_2000.pt"
    td = _physical_states()
    td.set("goal_pixels", td["next", "pixels"])
    picks = {}
    for compute in ("fp32", "bf16"):
        q = load_q(snapshot, compute)
        with q.evaluating():
            best, maps = q.greedy(td)
            _, valid = q.all_maps(*q._inputs(td))
        picks[compute] = q.geometry.action_of(best.rot, best.scale, best.row, best.col)
        if compute == "bf16":
            for i in range(len(td)):
                j = int(best.scale[i])
                assert int((maps[j][i][valid[j][i]] == best.value[i]).sum()) == 1, i
    same_bin = (picks["fp32"][:, 2:] == picks["bf16"][:, 2:]).all(dim=1)
    near = (picks["fp32"][:, :2] - picks["bf16"][:, :2]).norm(dim=1) <= 2.0
    assert int((same_bin & near).sum()) >= 9


def test_the_fcn_and_the_q_are_tensordict_modules():
    net = FoldFCN()
    assert isinstance(net, TensorDictModule) and isinstance(PixelQ(net, TRAIN_GRID, 32), TensorDictModuleBase)
    seq = TensorDictSequential(net)  # composes as a TensorDict module
    assert seq.in_keys == ["q_input"] and seq.out_keys == ["q_heatmaps"]
    with pytest.raises(ValueError, match=r"q_input must be \[B, 6, H, W\], got \(2, 3, 32, 32\)"):
        net(TensorDict({"q_input": torch.randn(2, 3, 32, 32)}, [2]))
    with pytest.raises(TypeError, match="needs a FoldFCN network, got Conv2d"):
        PixelQ(torch.nn.Conv2d(6, 1, 1), TRAIN_GRID, 32)
    q = PixelQ(net, TRAIN_GRID, 32)
    pix = torch.randint(0, 255, (2, 3, 32, 32, 3), dtype=torch.uint8)  # batch [2, 3]
    mask = torch.zeros(2, 3, 32, 32, dtype=torch.bool)
    mask[..., 8:24, 8:24] = True
    td = TensorDict({"pixels": pix, "goal_pixels": pix.flip(-2), "fabric_mask": mask}, [2, 3])
    with torch.no_grad():
        out = q(td.clone())
    sizes = q.geometry.canvas_sizes
    for j, size in enumerate(sizes):
        assert out["q_maps", f"scale_{j}"].shape == (2, 3, 8, size, size)
        assert out["pick_valid", f"scale_{j}"].dtype == torch.bool
    # the maps of one sample are those of the tensor path on that sample alone
    x = observation_input(pix[1, 2], pix[1, 2].flip(-2))
    maps, valid = q.all_maps(x, mask[1, 2][None])
    for j in range(len(sizes)):
        torch.testing.assert_close(out["q_maps", f"scale_{j}"][1, 2], maps[j][0], rtol=1e-5, atol=1e-6)
        assert torch.equal(out["pick_valid", f"scale_{j}"][1, 2], valid[j][0])
    # the greedy policy acts on that argmax and leaves the maps out of the env's tensordict
    acted = GreedyFoldPolicy(q)(td.clone())
    best = argmax_bins(*q.read_maps(out))
    assert torch.equal(acted["rotation_index"].reshape(-1), best.rot) and torch.equal(acted["scale_index"].reshape(-1), best.scale)
    assert "q_maps" not in acted.keys() and acted["action"].shape == (2, 3, 4)


# ---- canvases cropped to the fabric's window (PixelQ(crop=True)) ----------------------------------


@pytest.mark.parametrize("dilation,expected", [(1, (50, 43)), (3, (82, 75))])
def test_the_receptive_field_is_what_the_windows_assume(dilation, expected):
    """Heatmap pixel k reads input pixels k-50 .. k+43 at worst over the 8 stride phases (k-82 ..
    k+75 with the last encoder convolution dilated 3 times): measured structurally (positive weights,
    so no ReLU hides a dependence) and equal to what the crop windows use."""
    torch.manual_seed(0)
    net = FCNLayers(dilation=dilation).double()
    with torch.no_grad():
        for p in net.parameters():
            p.abs_().add_(0.01)
    before = after = 0
    for k in range(96, 104):
        x = torch.rand(1, 6, 200, 200, dtype=torch.float64, requires_grad=True)
        net(x)[0, 0, k, k].backward()
        read = (x.grad[0].abs().sum((0, 2)) > 0).nonzero().reshape(-1)
        before, after = max(before, k - int(read.min())), max(after, int(read.max()) - k)
    assert (before, after) == net.receptive_field == expected
    assert FoldFCN(dilation=dilation).receptive_field == expected


def test_a_dilation_that_is_not_a_whole_number_is_refused():
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=f"dilation must be a whole number >= 1, got {bad!r}"):
            FCNLayers(dilation=bad)


def test_canvas_windows_hold_every_needed_pixel_with_its_context():
    from foldrl.agent.qfunction import CanvasWindow

    need = torch.zeros(4, 184, 184, dtype=torch.bool)
    need[0, 60:70, 80:100] = True  # a pile in the middle
    need[1, 0:5, 170:184] = True  # at the canvas's corner: the window is cut by the edge
    need[2, 90, 91] = True  # one pixel (the loss's taken pick)
    before, after = FCNLayers().receptive_field
    windows = CanvasWindow.cover(need, (before, after))
    covered = sorted(int(i) for w in windows for i in w.items)
    assert covered == [0, 1, 2]  # canvas 3 needs nothing and gets no window
    for w in windows:
        assert w.height % 32 == 0 or w.height == 184
        assert w.width % 32 == 0 or w.width == 184
        for k, n in enumerate(w.items.tolist()):
            r0, c0 = int(w.rows[k]), int(w.cols[k])
            assert r0 % 8 == 0 and c0 % 8 == 0 and r0 + w.height <= 184 and c0 + w.width <= 184
            rows, cols = need[n].any(1).nonzero().reshape(-1), need[n].any(0).nonzero().reshape(-1)
            assert r0 == 0 or r0 <= int(rows.min()) - before
            assert c0 == 0 or c0 <= int(cols.min()) - before
            assert r0 + w.height == 184 or r0 + w.height > int(rows.max()) + after
            assert c0 + w.width == 184 or c0 + w.width > int(cols.max()) + after
    assert sum(w.height * w.width * len(w.items) for w in windows) < 3 * 184 * 184 / 2
    with pytest.raises(ValueError, match="multiple of 8"):
        CanvasWindow.cover(torch.ones(1, 100, 100, dtype=torch.bool), (50, 43))


def _physical_states(n: int = 10):
    """Real physical states: every 30th transition of the committed 64 px dataset (piles and flat towels)."""
    from helpers import ROOT

    from foldrl.data.dataset import FoldDataset

    return FoldDataset.open(ROOT / "datasets" / "random_sapien_64px_300")[torch.arange(0, 30 * n, 30)]


@pytest.mark.parametrize("scaled,grid,dilation", [(True, TRAIN_GRID, 1), (True, TEST_GRID, 1), (False, TRAIN_GRID, 1),
                                                   (True, TRAIN_GRID, 3)])
def test_cropped_maps_equal_whole_maps_at_every_pick(scaled, grid, dilation):
    """On real physical states the cropped Q-maps equal the whole ones at every valid pick (to fp32
    rounding), the greedy choices are the same, and the crop leaves part of the maps uncomputed:
    with the paper's network and with a dilated one, whose windows are wider."""
    torch.manual_seed(2)
    td = _physical_states()
    net = FoldFCN(out_channels=1 if scaled else len(grid.scales), dilation=dilation).eval()
    x, mask = observation_input(td["pixels"], td["next", "pixels"]), td["fabric_mask"]
    res = 64 * dilation  # the dilated net's windows span a whole 64 px canvas: the states upsampled `dilation` times
    if dilation > 1:
        x = x.repeat_interleave(dilation, -1).repeat_interleave(dilation, -2)
        mask = mask.repeat_interleave(dilation, -1).repeat_interleave(dilation, -2)
    q = PixelQ(net, grid, res, scaled=scaled)
    assert q.crop
    with torch.no_grad():
        whole, valid = q.all_maps(x, mask, crop=False)
        cropped, valid_c = q.all_maps(x, mask)
    skipped = 0
    for w, c, v, vc in zip(whole, cropped, valid, valid_c):
        assert torch.equal(v, vc)
        torch.testing.assert_close(c[v], w[v], rtol=1e-5, atol=1e-6)
        assert not torch.isnan(w).any()
        skipped += int(torch.isnan(c).sum())
    if scaled:
        assert skipped > 0  # the largest canvases of the piles are cropped
    a, b = argmax_bins(whole, valid), argmax_bins(cropped, valid_c)
    for key in ("rot", "scale", "row", "col"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key


@pytest.mark.parametrize("cql_weight", [0.0, 0.3])
def test_cropped_loss_equals_the_whole_canvas_loss(cql_weight):
    """The DQN loss on a fixed batch of physical transitions (half terminal): loss, targets, the taken
    Q, the CQL gap and every gradient are those of whole canvases."""
    from foldrl.agent.objectives import FoldDQNLoss

    td = _physical_states()
    td.set("goal_pixels", td["next", "pixels"])
    td.set(("next", "goal_pixels"), td["pixels"])  # the goal is not reached: non-terminal samples bootstrap
    td.set(("next", "reward"), torch.zeros(10, 1))
    td.set(("next", "terminated"), (torch.arange(10) % 2 == 0).reshape(10, 1))
    results = []
    for crop in (False, True):
        torch.manual_seed(0)
        loss = FoldDQNLoss(PixelQ(FoldFCN(), TRAIN_GRID, 64, crop=crop), cql_weight=cql_weight, cql_temperature=0.1,
                           cql_other_bins=3)
        torch.manual_seed(1)  # the CQL term's other bins
        out = loss(td)
        out["loss"].backward()
        results.append((out.detach(), [p.grad.clone() for p in loss.parameters() if p.grad is not None]))
    (whole, grads_w), (cropped, grads_c) = results
    for key in ("loss", "td_loss", "target", "q_taken", "cql_gap"):
        torch.testing.assert_close(cropped[key], whole[key], rtol=1e-5, atol=1e-6)
    assert float(whole["target"]) != 0.0  # the bootstrapped targets were computed
    assert len(grads_w) == len(grads_c) > 0
    for gw, gc in zip(grads_w, grads_c):
        torch.testing.assert_close(gc, gw, rtol=1e-4, atol=1e-6)
