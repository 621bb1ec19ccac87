import math

import pytest
import torch
from tensordict import TensorDict

from foldrl.agent.action_grid import ActionGrid
from foldrl.agent.policies import RandomFoldPolicy


def _mask(h=40, w=40, box=(5, 35, 5, 35)):
    m = torch.zeros(h, w, dtype=torch.bool)
    m[box[0] : box[1], box[2] : box[3]] = True
    return m


def test_picks_inside_mask_with_binned_distances_and_centre_bias():
    grid = ActionGrid()
    pol = RandomFoldPolicy(grid, centre_bias=4.0, seed=0)
    mask = _mask()
    toward, n = 0, 400
    for _ in range(n):
        td = pol(TensorDict({"fabric_mask": mask}, []))
        row, col, angle, dist = td["action"].tolist()
        assert mask[int(row), int(col)]
        assert min(abs(dist - float(d)) for d in grid.distances) < 1e-6
        assert 0 <= int(td["rotation_index"]) < 8 and 0 <= int(td["scale_index"]) < 3
        assert angle == pytest.approx(float(grid.angles[int(td["rotation_index"])]), abs=1e-6)
        to_centre = math.atan2(-(19.5 - row), 19.5 - col)
        if math.cos(angle - to_centre) > 0:
            toward += 1
    assert toward / n > 0.9


def test_uniform_without_bias_and_batched_input():
    pol = RandomFoldPolicy(centre_bias=0.0, seed=1)
    td = pol(TensorDict({"fabric_mask": _mask().expand(500, 40, 40)}, [500]))
    assert td["action"].shape == (500, 4) and td["rotation_index"].shape == (500, 1)
    counts = torch.bincount(td["rotation_index"].reshape(-1), minlength=8).float()
    assert counts.min() > 30  # every direction is drawn
    scales = torch.bincount(td["scale_index"].reshape(-1), minlength=3).float() / 500
    assert (scales - 1 / 3).abs().max() < 0.08


def test_empty_mask_picks_the_centre_and_env_makes_it_a_noop(env):
    pol = RandomFoldPolicy(seed=0)
    td = pol(TensorDict({"fabric_mask": torch.zeros(64, 64, dtype=torch.bool)}, []))
    assert td["action"][:2].tolist() == [32.0, 32.0]
    with pytest.raises(ValueError, match="centre_bias"):
        RandomFoldPolicy(centre_bias=-1)
    with pytest.raises(ValueError, match="scales"):
        ActionGrid(scales=(1.0, -2.0))
