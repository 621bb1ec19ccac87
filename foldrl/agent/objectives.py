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
  ``DiscreteCQLLoss``, ``t * logsumexp_a (Q(s, a) / t) - Q(s, a_taken)`` (temperature ``t``: 1 is
  TorchRL's form; a small one weighs the picks valued highest, those a greedy choice would make), on
  the samples whose relabelled goal the taken fold reached, with ``a`` over the fabric pixels of the
  taken bin's map (computed for the Q-value anyway) and of ``cql_other_bins`` other bins drawn at
  random. There the taken fold is the one that makes the goal, so the term teaches which fold makes
  which goal instead of lifting every pick; it counters the greedy target's overestimation (a max
  over thousands of folds of a map that barely depends on the goal).
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from torch.nn import functional as F
from torchrl.objectives import LossModule

from foldrl.agent.qfunction import PixelQ, observation_input

__all__ = ["FoldDQNLoss"]


class FoldDQNLoss(LossModule):
    value_network: PixelQ
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, q: PixelQ, gamma: float = 0.5, huber_delta: float = 1.0, cql_weight: float = 0.0,
                 cql_temperature: float = 1.0, cql_other_bins: int = 0) -> None:
        super().__init__()
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        if not cql_weight >= 0.0:
            raise ValueError(f"cql_weight must be >= 0, got {cql_weight!r}")
        if not cql_temperature > 0.0:
            raise ValueError(f"cql_temperature must be > 0, got {cql_temperature!r}")
        self.gamma = float(gamma)
        self.cql_weight = float(cql_weight)
        self.cql_temperature = float(cql_temperature)
        n_bins = q.grid.rotations * len(q.grid.scales)
        if not 0 <= cql_other_bins < n_bins:
            raise ValueError(f"cql_other_bins must be in [0, {n_bins - 1}] for a {q.grid.rotations}x{len(q.grid.scales)} grid, got {cql_other_bins!r}")
        self.cql_other_bins = int(cql_other_bins)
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
        """``Q(s, a_taken)`` ``[B]`` and, where ``contrast`` is True, the CQL gap ``t logsumexp (Q / t) - Q(s, a_taken)``
        over the fabric pixels (and the taken pixel) of the taken bin's map and of ``cql_other_bins``
        other bins drawn at random (torch's generator, so a resume draws the same); 0 elsewhere."""
        q = self.value_network
        n = x.shape[0]
        q_sa = torch.empty(n, dtype=torch.float32, device=x.device)
        gap = torch.zeros(n, dtype=torch.float32, device=x.device)
        candidates: dict[int, list[torch.Tensor]] = {}  # sample -> the Q-values its logsumexp runs over

        def add(idx, rots, j, maps, taken=None):
            valid = q.pick_mask(mask[idx], rots, j)
            if taken is not None:  # the taken pixel joins the pool once, below
                valid[(torch.arange(len(idx), device=x.device), *taken)] = False
            for k, b in enumerate(idx.tolist()):
                candidates.setdefault(b, []).append(maps[k][valid[k]])

        fabric = mask & contrast.reshape(-1, 1, 1)  # the contrasted samples' maps are read on the fabric
        for j, idx, maps in q.maps_by_scale(x, rot, scale, pixel=(row, col), fabric=fabric):
            q_sa[idx] = maps[torch.arange(len(idx), device=x.device), row[idx], col[idx]]
            sel = contrast[idx].nonzero().reshape(-1)
            if len(sel):
                add(idx[sel], rot[idx[sel]], j, maps[sel], taken=(row[idx[sel]], col[idx[sel]]))
        chosen = contrast.nonzero().reshape(-1)
        if len(chosen) and self.cql_other_bins:
            n_rot, n_scale = q.grid.rotations, len(q.grid.scales)
            taken_bin = (rot[chosen] * n_scale + scale[chosen])[:, None]
            # other bins without the taken one: uniform over the remaining n_rot * n_scale - 1
            # drawn on the CPU generator whatever the device, so that a resume draws the same
            other = torch.rand(len(chosen), n_rot * n_scale - 1).argsort(dim=1)[:, : self.cql_other_bins].to(x.device)
            other = other + (other >= taken_bin).long()
            samples = chosen[:, None].expand_as(other).reshape(-1)
            o_rot, o_scale = (other // n_scale).reshape(-1), (other % n_scale).reshape(-1)
            for j, k, maps in q.maps_by_scale(x[samples], o_rot, o_scale, fabric=mask[samples]):
                add(samples[k], o_rot[k], j, maps)
        t = self.cql_temperature
        for b, values in candidates.items():
            pool = torch.cat(values + [q_sa[b : b + 1]])
            gap[b] = t * torch.logsumexp(pool / t, dim=0) - q_sa[b]
        return q_sa, gap

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        q = self.value_network
        x = observation_input(tensordict["pixels"], tensordict["goal_pixels"])
        x_next = observation_input(tensordict["next", "pixels"], tensordict["next", "goal_pixels"])
        # the bins on the CPU (the grid's tables live there), then on the batch's device
        rot, scale, row, col, inside = (t.to(x.device) for t in q.geometry.bins_of(tensordict["action"].cpu()))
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
