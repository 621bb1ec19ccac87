"""The paper's random data-collection policy.

* pick: a pixel of the fabric mask, uniformly at random;
* distance: one of the grid's distance bins, uniformly;
* direction: one of the grid's rotation bins, biased toward the workspace centre -- bin ``i`` is
  drawn with probability proportional to ``exp(centre_bias * cos(angle_i - angle_to_centre))``
  (``centre_bias=0``: uniform; the default 4 gives the bin nearest the centre direction ~59%, its two
  neighbours ~18% each, the rest ~5%). The paper only says the direction is biased to the centre,
  which keeps random folds from pulling the towel out of view: on the analytic env, 300 folds at
  bias 2 left the view empty after 10% of the folds, at bias 4 after none.

Besides ``action`` it writes the bins it used, ``rotation_index`` and ``scale_index``. An empty mask
(no fabric in view) gives a pick at the image centre, which the env executes as a no-op.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from foldrl.agent.action_grid import ActionGrid
from foldrl.settings import CENTRE_BIAS

__all__ = ["RandomFoldPolicy"]


class RandomFoldPolicy(TensorDictModuleBase):
    in_keys = ["fabric_mask"]
    out_keys = ["action", "rotation_index", "scale_index"]

    def __init__(self, grid: ActionGrid | None = None, centre_bias: float = CENTRE_BIAS, seed: int | None = None) -> None:
        super().__init__()
        if not (math.isfinite(centre_bias) and centre_bias >= 0):
            raise ValueError(f"centre_bias must be a finite number >= 0, got {centre_bias!r}")
        self.grid = grid or ActionGrid()
        self.centre_bias = float(centre_bias)
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() if seed is None else int(seed))

    def _one(self, mask: torch.Tensor) -> tuple[torch.Tensor, int, int]:
        h, w = mask.shape
        centre_r, centre_c = (h - 1) / 2.0, (w - 1) / 2.0
        idx = torch.nonzero(mask.reshape(-1)).reshape(-1)
        if len(idx):
            flat = int(idx[torch.randint(len(idx), (1,), generator=self.generator)])
            row, col = divmod(flat, w)
        else:
            row, col = int(round(centre_r)), int(round(centre_c))
        to_centre = math.atan2(-(centre_r - row), centre_c - col)  # image frame, y up
        logits = self.centre_bias * torch.cos(self.grid.angles - to_centre)
        rot = int(torch.multinomial(torch.softmax(logits, 0), 1, generator=self.generator))
        scale = int(torch.randint(len(self.grid.scales), (1,), generator=self.generator))
        action = torch.tensor(
            [row, col, float(self.grid.angles[rot]), float(self.grid.distances[scale])], dtype=torch.float32
        )
        return action, rot, scale

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = tensordict["fabric_mask"]
        batch = mask.shape[:-2]
        flat = mask.reshape(-1, *mask.shape[-2:])
        outs = [self._one(m) for m in flat]
        tensordict.set("action", torch.stack([o[0] for o in outs]).reshape(*batch, 4))
        tensordict.set("rotation_index", torch.tensor([o[1] for o in outs], dtype=torch.int64).reshape(*batch, 1))
        tensordict.set("scale_index", torch.tensor([o[2] for o in outs], dtype=torch.int64).reshape(*batch, 1))
        return tensordict
