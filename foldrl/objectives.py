"""The goal-conditioned pixel-wise DQN objective as a TorchRL ``LossModule``.

For a batch of (relabelled) transitions:

* ``Q(s, a)`` is read at the single pixel of the taken action in its own rotated/scaled canvas
  (:meth:`GridGeometry.bins_of`); transitions whose pick falls off that canvas are left out;
* the target is ``y = r + gamma * Q_target(s', argmax_a' Q(s', a'))`` (double DQN: the online
  network picks over all rotations x scales x fabric pixels of ``s'``, the target network scores it),
  with no bootstrap where the relabelled goal is reached (``terminated``: the greedy argmax is
  computed only for the other samples);
* Huber loss, ``gamma = 0.5`` (the paper). The target network's parameters are TorchRL's
  ``target_value_network_params``, kept by a ``HardUpdate``/``SoftUpdate`` updater;
* optionally (``cql_weight > 0``, not in the paper) the discrete CQL term of TorchRL's
  ``DiscreteCQLLoss``, ``logsumexp_a Q(s, a) - Q(s, a_taken)``, on the samples whose relabelled goal
  the taken fold reached, with ``a`` over the fabric pixels of the taken bin's map (computed for the
  Q-value anyway). There the taken fold is the one that makes the goal, so the term teaches which
  pick makes which goal instead of lifting every pick; it counters the greedy target's
  overestimation (a max over thousands of picks of a map that barely depends on the goal).
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from torch.nn import functional as F
from torchrl.objectives import LossModule

from foldrl.qfunction import PixelQ, observation_input

__all__ = ["FoldDQNLoss"]


class FoldDQNLoss(LossModule):
    value_network: PixelQ
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, q: PixelQ, gamma: float = 0.5, huber_delta: float = 1.0, cql_weight: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        if not cql_weight >= 0.0:
            raise ValueError(f"cql_weight must be >= 0, got {cql_weight!r}")
        self.gamma = float(gamma)
        self.cql_weight = float(cql_weight)
        self.huber_delta = float(huber_delta)
        self.convert_to_functional(q, "value_network", create_target_params=True)

    @property
    def q(self) -> PixelQ:
        return self.value_network

    @contextlib.contextmanager
    def online(self):
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            yield self.value_network

    def export_q(self) -> PixelQ:
        """A standalone copy of the online Q (for acting and evaluation)."""
        import copy

        with self.online() as q:
            return copy.deepcopy(q)

    def next_values(self, next_td: TensorDictBase, x_next: torch.Tensor, bootstrap: torch.Tensor) -> torch.Tensor:
        """``Q_target(s', argmax_a' Q_online(s', a'))`` for the samples where ``bootstrap`` is True, 0
        elsewhere and where ``s'`` shows no fabric. The greedy argmax over every bin (the bulk of a
        step) runs only on the bootstrapped samples: a terminal sample's target needs none."""
        q = self.value_network
        q_next = torch.zeros(bootstrap.shape[0], dtype=torch.float32, device=x_next.device)
        idx = bootstrap.nonzero().reshape(-1)
        if len(idx) == 0:
            return q_next
        with self.value_network_params.data.to_module(q, preserve_module_state=False):
            best, _ = q.greedy(next_td[idx])
        with self.target_value_network_params.to_module(q, preserve_module_state=False):
            values = q.values_at(x_next[idx], best.rot, best.scale, best.row, best.col)
        q_next[idx] = torch.where(torch.isinf(best.value), torch.zeros_like(values), values)  # no fabric in s'
        return q_next

    def taken_values(self, x, mask, rot, scale, row, col, contrast: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``Q(s, a_taken)`` ``[B]`` and, where ``contrast`` is True, the CQL gap ``logsumexp Q - Q(s, a_taken)``
        over the fabric pixels (and the taken pixel) of the taken bin's map; 0 elsewhere."""
        q = self.value_network
        q_sa = torch.empty(x.shape[0], dtype=torch.float32, device=x.device)
        gap = torch.zeros(x.shape[0], dtype=torch.float32, device=x.device)
        for j in scale.unique().tolist():
            idx = (scale == j).nonzero().reshape(-1)
            maps = q.maps(x[idx], rot[idx], j).float()
            pick = torch.arange(len(idx), device=x.device), row[idx], col[idx]
            q_sa[idx] = maps[pick]
            sel = contrast[idx].nonzero().reshape(-1)
            if len(sel):
                valid = q.pick_mask(mask[idx[sel]], rot[idx[sel]], j)
                valid[torch.arange(len(sel), device=x.device), row[idx[sel]], col[idx[sel]]] = True
                lse = torch.logsumexp(torch.where(valid, maps[sel], float("-inf")).flatten(1), dim=1)
                gap[idx[sel]] = lse - q_sa[idx[sel]]
        return q_sa, gap

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        q = self.value_network
        x = observation_input(tensordict["pixels"], tensordict["goal_pixels"])
        x_next = observation_input(tensordict["next", "pixels"], tensordict["next", "goal_pixels"])
        rot, scale, row, col, inside = q.geometry.bins_of(tensordict["action"])
        reward = tensordict["next", "reward"].reshape(-1).float()
        terminal = tensordict["next", "terminated"].reshape(-1)
        contrast = inside & terminal if self.cql_weight > 0 else torch.zeros_like(inside)
        with self.value_network_params.to_module(q, preserve_module_state=False):
            q_sa, gap = self.taken_values(x, tensordict["fabric_mask"], rot, scale, row, col, contrast)
        with torch.no_grad():
            q_next = self.next_values(tensordict["next"], x_next, ~terminal)
            target = reward + self.gamma * q_next
        if not inside.any():
            td_loss = q_sa.sum() * 0.0
        else:
            td_loss = F.huber_loss(q_sa[inside], target[inside], delta=self.huber_delta)
        cql = gap[contrast].mean() if contrast.any() else gap.sum() * 0.0
        return TensorDict(
            {
                "loss": td_loss + self.cql_weight * cql,
                "td_loss": td_loss.detach(),
                "cql_gap": cql.detach(),
                "q_taken": q_sa.detach().mean(),
                "target": target.mean(),
                "used": inside.float().mean(),
            },
            batch_size=[],
        )
