"""The greedy fold policy: argmax of a :class:`~foldrl.agent.qfunction.PixelQ` over the action grid.

Reads ``pixels``, ``fabric_mask`` and ``goal_pixels``; runs the Q module on them (its per-bin
Q-maps stay out of the env's tensordict); writes the physical ``action`` for the env,
the bins it chose (``rotation_index``, ``scale_index``), its ``q_value``, and -- with
``keep_heatmaps=True`` -- ``q_heatmap``: the Q-map of the chosen rotation/scale mapped back to the
original image frame (NaN where the rotated canvas does not reach), for visualisation.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from foldrl.agent.qfunction import PixelQ

__all__ = ["GreedyFoldPolicy"]


class GreedyFoldPolicy(TensorDictModuleBase):
    in_keys = ["pixels", "fabric_mask", "goal_pixels"]
    out_keys = ["action", "rotation_index", "scale_index", "q_value"]

    def __init__(self, q: PixelQ, keep_heatmaps: bool = False) -> None:
        super().__init__()
        self.q = q
        self.keep_heatmaps = keep_heatmaps
        if keep_heatmaps:
            self.out_keys = [*self.out_keys, "q_heatmap"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict["pixels"].shape[:-3]
        mask_shape = tensordict["fabric_mask"].shape[-2:]
        with self.q.evaluating():
            best, q_maps = self.q.greedy(tensordict, crop=False if self.keep_heatmaps else None)
            action = self.q.geometry.action_of(best.rot, best.scale, best.row, best.col)
            tensordict.set("action", action.reshape(*batch, 4))
            tensordict.set("rotation_index", best.rot.reshape(*batch, 1))
            tensordict.set("scale_index", best.scale.reshape(*batch, 1))
            tensordict.set("q_value", best.value.reshape(*batch, 1))
            if self.keep_heatmaps:
                rows = []
                for b in range(best.rot.shape[0]):
                    j, r = int(best.scale[b]), int(best.rot[b])
                    chosen = q_maps[j][b : b + 1, r : r + 1]
                    rows.append(self.q.geometry.unwarp(chosen, torch.tensor([r]), j)[0, 0].to(best.rot.device))
                tensordict.set("q_heatmap", torch.stack(rows).reshape(*batch, *mask_shape))
        return tensordict
