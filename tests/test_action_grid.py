import math

import pytest
import torch

from foldrl.agent.action_grid import TEST_GRID, TRAIN_GRID, ActionGrid, GridGeometry


def test_bins_and_distances():
    assert TRAIN_GRID.distances.tolist() == pytest.approx([0.065, 0.13, 0.26])
    assert TRAIN_GRID.angles.tolist() == pytest.approx([i * math.pi / 4 for i in range(8)])
    assert TEST_GRID.rotations == 16 and len(TEST_GRID.scales) == 5


@pytest.mark.parametrize("grid", [TRAIN_GRID, TEST_GRID])
@pytest.mark.parametrize("res", [64, 200])
def test_pixel_mapping_round_trips(grid, res):
    geo = GridGeometry(grid, res)
    g = torch.Generator().manual_seed(0)
    n = 500
    row, col = torch.rand(n, generator=g) * (res - 1), torch.rand(n, generator=g) * (res - 1)
    rot = torch.randint(grid.rotations, (n,), generator=g)
    scale = torch.randint(len(grid.scales), (n,), generator=g)
    rt, ct = geo.to_transformed(row, col, rot, scale)
    r2, c2 = geo.from_transformed(rt, ct, rot, scale)
    torch.testing.assert_close(r2, row.double(), atol=1e-9, rtol=0)
    torch.testing.assert_close(c2, col.double(), atol=1e-9, rtol=0)


@pytest.mark.parametrize("res", [64, 200])
def test_logged_actions_round_trip_exactly_through_bins(res):
    """bins + transformed pixel -> physical action -> the same bins and pixel, for every bin."""
    geo = GridGeometry(TRAIN_GRID, res)
    for scale in range(3):
        size = geo.canvas(scale)
        rt, ct = torch.meshgrid(torch.arange(0, size, 7), torch.arange(0, size, 5), indexing="ij")
        rt, ct = rt.reshape(-1), ct.reshape(-1)
        for rot in range(8):
            action = geo.action_of(torch.full_like(rt, rot), torch.full_like(rt, scale), rt, ct)
            inside = (action[:, 0] > -0.5) & (action[:, 0] < res - 0.5) & (action[:, 1] > -0.5) & (action[:, 1] < res - 0.5)
            r, s, rt2, ct2, ok = geo.bins_of(action[inside])
            assert (r == rot).all() and (s == scale).all() and ok.all()
            assert torch.equal(rt2, rt[inside]) and torch.equal(ct2, ct[inside])
    # integer picks of the random policy map to a transformed pixel within half a canvas pixel
    c = res // 2
    action = torch.tensor([[c - 10.0, c + 7.0, 3 * math.pi / 4, 0.26], [c + 3.0, c - 12.0, 0.0, 0.065]])
    rot, scale, rt, ct, inside = geo.bins_of(action)
    assert rot.tolist() == [3, 0] and scale.tolist() == [2, 0] and inside.all()
    back = geo.action_of(rot, scale, rt, ct)
    # half a canvas pixel of scale 0.5 is one original pixel (per axis)
    assert (back[:, :2] - action[:, :2]).abs().max() <= 1.0 + 1e-5
    # every original pixel, corners included, lands on the canvas at every rotation and scale
    corners = torch.tensor([[0.0, 0.0], [0.0, res - 1.0], [res - 1.0, 0.0], [res - 1.0, res - 1.0]])
    for rot in range(8):
        for d in TRAIN_GRID.distances.tolist():
            acts = torch.cat([corners, torch.full((4, 1), rot * math.pi / 4), torch.full((4, 1), d)], 1)
            assert geo.bins_of(acts)[4].all()


def test_off_grid_action_is_an_error_naming_it():
    geo = GridGeometry(TRAIN_GRID, 64)
    with pytest.raises(ValueError, match=r"not on the action grid"):
        geo.bins_of(torch.tensor([[10.0, 10.0, 0.3, 0.13]]))
    with pytest.raises(ValueError, match=r"0.2"):
        geo.bins_of(torch.tensor([[10.0, 10.0, 0.0, 0.2]]))


@pytest.mark.parametrize("rot, scale", [(0, 1), (1, 0), (2, 2), (3, 1), (6, 0), (5, 2)])
def test_warp_moves_a_point_where_the_mapping_says_and_the_fold_direction_to_the_right(rot, scale):
    res = 64
    geo = GridGeometry(TRAIN_GRID, res)
    img = torch.zeros(1, 1, res, res)
    r0, c0 = 24, 40
    img[0, 0, r0, c0] = 1.0
    # a second point one unit fold away in direction angle_rot
    step_px = 8.0
    angle = float(TRAIN_GRID.angles[rot])
    r1, c1 = round(r0 - step_px * math.sin(angle)), round(c0 + step_px * math.cos(angle))
    img[0, 0, r1, c1] = 1.0
    out = geo.warp(img, torch.tensor([rot]), scale)
    assert out.shape[-1] == geo.canvas(scale)
    rt, ct = geo.to_transformed(torch.tensor([r0, r1]), torch.tensor([c0, c1]), torch.tensor([rot, rot]), torch.tensor([scale, scale]))
    for r, c in zip(rt.tolist(), ct.tolist()):
        win = out[0, 0, max(0, round(r) - 1) : round(r) + 2, max(0, round(c) - 1) : round(c) + 2]
        assert win.sum() > 0.2 * min(1.0, geo.beta(scale) ** 2)
    # in the canvas the pair lies along +col: same row, the second to the right
    assert abs(rt[1] - rt[0]) < 1.0 + 1e-6 and ct[1] > ct[0]


def test_unwarp_inverts_warp_where_covered():
    res = 48
    geo = GridGeometry(TRAIN_GRID, res)
    yy, xx = torch.meshgrid(torch.arange(res, dtype=torch.float32), torch.arange(res, dtype=torch.float32), indexing="ij")
    blob = lambda r, c: torch.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * 6.0**2))  # noqa: E731
    smooth = torch.stack([blob(20, 28), blob(26, 18) + 0.5 * blob(30, 30)])[:, None]
    for scale in range(3):
        rot = torch.tensor([1, 4])
        back = geo.unwarp(geo.warp(smooth, rot, scale), rot, scale)
        covered = ~torch.isnan(back)
        centre = torch.zeros_like(covered)
        centre[..., 12:36, 12:36] = True
        assert covered[centre].all()
        err = (back[covered & centre] - smooth[covered & centre]).abs().max()
        assert err < 0.03, (scale, err)


def test_noscale_geometry_rotates_without_scaling():
    geo = GridGeometry(ActionGrid(), 64, scaled=False)
    assert geo.canvas_sizes == [96, 96, 96]  # the diagonal, 91 px, rounded up to the network's stride
    rt, ct = geo.to_transformed(torch.tensor([10.0]), torch.tensor([20.0]), torch.tensor([0]), torch.tensor([2]))
    assert (float(rt), float(ct)) == pytest.approx((10.0 + 16.0, 20.0 + 16.0))  # same scale, centred on the larger canvas


@pytest.mark.parametrize("res", [32, 64, 100, 200])
@pytest.mark.parametrize("grid", [TRAIN_GRID, TEST_GRID])
def test_every_canvas_is_a_multiple_of_8_that_holds_the_diagonal(grid, res):
    for scaled in (True, False):
        geo = GridGeometry(grid, res, scaled=scaled)
        for j, size in enumerate(geo.canvas_sizes):
            diagonal = geo.beta(j) * res * math.sqrt(2)
            assert size % 8 == 0 and diagonal <= size < diagonal + 8, (scaled, j, size)
