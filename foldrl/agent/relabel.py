"""Hindsight goal relabelling and augmentation, as TorchRL replay-buffer transforms.

``HindsightGoals`` applies the paper's rule to every sampled transition independently: with
probability ``ratio`` (0.5) the goal is the achieved next observation, otherwise the observation of
a uniformly random dataset transition; the reward is 1 iff the goal *is* the next observation
(pixel-identical, so a random draw that happens to equal it counts too), and such transitions are
terminal. With ``future`` > 0 (an extension, 0 by default) that share of the samples takes instead
an observation reached later in the same episode, two to all remaining folds on (HER's "future"
strategy, Andrychowicz et al., 2017): a goal that the recorded folds reach in two or more steps,
so its value is learnt by bootstrapping along the episode, where a random dataset observation
almost never lies within reach. The last fold of an episode has no later observation and keeps its
random goal, so the share of reached goals stays ``ratio``.

Why not ``torchrl.data.HERReplayBuffer``: its relabelled share is a fixed count (the first
``int(n * her_ratio)`` of each batch) rather than a per-sample coin, it needs the un-relabelled goal
and reward stored in every transition (a second copy of every next image), and it silently skips
relabelling when the storage holds no episode boundary -- the random datasets here store none.

``RandomRigidShift`` moves observation, next observation and goal by one small random rotation
and translation about the image centre, and the pick pixel with them; fold angle and distance stay
on their bins (the paper's "small random translation and rotation noise").

``RandomMirror`` (an extension, off by default) reflects a sample left to right: observation, next
observation, goal and masks, the pick pixel with them, and the fold's angle phi to pi - phi, which
lies on the grid when the rotation bins are even in number. Folding cloth is mirror-symmetric, so
the reflected transition is one the robot could have made.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch.nn import functional as F
from torchrl.envs.transforms import Transform

__all__ = ["HindsightGoals", "RandomMirror", "RandomRigidShift", "check_hindsight"]


def check_hindsight(ratio, future) -> None:
    """Refuse hindsight shares that are not probabilities summing to at most 1 (the rest: random goals)."""
    if not (0.0 <= ratio <= 1.0 and 0.0 <= future <= 1.0 and ratio + future <= 1.0):
        raise ValueError(f"her_ratio and her_future must be shares in [0, 1] summing to at most 1, "
                         f"got {ratio!r} and {future!r}")


class HindsightGoals(Transform):
    """Relabels sampled transitions' goals (above). For ``future`` > 0 it needs, per transition of
    ``storage``, how many folds after it continue its episode (``later``:
    :meth:`~foldrl.data.dataset.FoldDataset.later_folds`), and finds a sample's transition by the
    ``index`` field that every dataset record carries (its position in ``storage``)."""

    def __init__(self, storage, ratio: float = 0.5, seed: int | None = None, future: float = 0.0,
                 later: torch.Tensor | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        check_hindsight(ratio, future)
        if future > 0 and (later is None or len(later) != len(storage)):
            raise ValueError("future goals need the later folds of every transition of the storage")
        self.storage = storage
        self.ratio, self.future = float(ratio), float(future)
        self.later = later
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() if seed is None else int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.batch_size[0]
        next_pixels = tensordict["next", "pixels"]
        coin = torch.rand(n, generator=self.generator)
        use_next = coin < self.ratio
        idx = torch.randint(len(self.storage), (n,), generator=self.generator)
        random_obs = self.storage[idx]["pixels"]
        goal = torch.where(use_next[:, None, None, None], next_pixels, random_obs)
        use_future = torch.zeros(n, dtype=torch.bool)  # the samples given a later observation
        if self.future > 0:  # no extra draws otherwise: runs without future goals stay as they were
            use_future = (coin >= self.ratio) & (coin < self.ratio + self.future)
            where = tensordict["index"].reshape(-1)
            later = self.later[where]
            ahead = (torch.rand(n, generator=self.generator) * later).long() + 1  # 1 .. later, uniformly
            use_future &= later > 0
            if use_future.any():
                goal[use_future] = self.storage[where[use_future] + ahead[use_future]]["next", "pixels"]
        reached = (goal == next_pixels).flatten(1).all(dim=1)
        tensordict.set("goal_pixels", goal)
        tensordict.set(("next", "goal_pixels"), goal)
        tensordict.set(("next", "reward"), reached.float()[:, None])
        tensordict.set(("next", "terminated"), reached[:, None])
        tensordict.set("her_next_goal", use_next[:, None])
        tensordict.set("her_future_goal", use_future[:, None])
        return tensordict

    _call = forward


class RandomRigidShift(Transform):
    def __init__(self, max_rotation_deg: float = 3.0, max_shift_px: float = 2.0, seed: int | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if max_rotation_deg < 0 or max_shift_px < 0:
            raise ValueError(f"augmentation bounds must be >= 0, got {max_rotation_deg!r} deg, {max_shift_px!r} px")
        self.max_rotation = math.radians(max_rotation_deg)
        self.max_shift = float(max_shift_px)
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() if seed is None else int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.batch_size[0]
        res = tensordict["pixels"].shape[-2]
        u = lambda: torch.rand(n, generator=self.generator) * 2 - 1  # noqa: E731
        angle, sx, sy = u() * self.max_rotation, u() * self.max_shift, u() * self.max_shift
        cos, sin = torch.cos(angle), torch.sin(angle)
        # content rotated by +angle (counter-clockwise as seen) and shifted by (sx, sy) pixels (x right, y down).
        # grid maps output normalised coords to input: inverse motion.
        tx, ty = 2 * sx / res, 2 * sy / res
        theta = torch.zeros(n, 2, 3)
        theta[:, 0, 0], theta[:, 0, 1] = cos, -sin
        theta[:, 1, 0], theta[:, 1, 1] = sin, cos
        theta[:, 0, 2] = -(cos * tx - sin * ty)
        theta[:, 1, 2] = -(sin * tx + cos * ty)
        grid = F.affine_grid(theta, [n, 3, res, res], align_corners=False)

        def move(key):
            img = tensordict[key].permute(0, 3, 1, 2).float()
            out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
            tensordict.set(key, out.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1))

        for key in ("pixels", ("next", "pixels"), "goal_pixels", ("next", "goal_pixels")):
            if key in tensordict.keys(include_nested=True):
                move(key)
        for key in ("fabric_mask", ("next", "fabric_mask")):
            if key in tensordict.keys(include_nested=True):
                m = tensordict[key][:, None].float()
                tensordict.set(key, F.grid_sample(m, grid, mode="nearest", padding_mode="zeros", align_corners=False)[:, 0] > 0.5)
        # the pick pixel moves with the content: rotate by +angle about the centre, then shift
        c = (res - 1) / 2.0
        action = tensordict["action"].clone()
        dx, dy = action[:, 1] - c, action[:, 0] - c  # x right, y down
        # rotating content counter-clockwise as seen means, in y-down coordinates, (x, y) -> (x cos + y sin, -x sin + y cos)
        nx = cos * dx + sin * dy
        ny = -sin * dx + cos * dy
        action[:, 1] = (c + nx + sx).clamp(-0.5, res - 0.5)
        action[:, 0] = (c + ny + sy).clamp(-0.5, res - 0.5)
        tensordict.set("action", action)
        return tensordict

    _call = forward


class RandomMirror(Transform):
    """Reflects each sample left to right with probability ``p`` (its own coin), as described above."""

    IMAGE_KEYS = ("pixels", ("next", "pixels"), "goal_pixels", ("next", "goal_pixels"), "fabric_mask", ("next", "fabric_mask"))

    def __init__(self, rotations: int, p: float = 0.5, seed: int | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if rotations < 2 or rotations % 2:
            raise ValueError(f"mirroring needs an even number of rotation bins (phi -> pi - phi), got {rotations!r}")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p!r}")
        self.rotations, self.p = int(rotations), float(p)
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() if seed is None else int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.batch_size[0]
        flip = torch.rand(n, generator=self.generator) < self.p
        if not flip.any():
            return tensordict
        for key in self.IMAGE_KEYS:
            if key in tensordict.keys(include_nested=True):
                images = tensordict[key]  # [N, H, W(, C)]: the width is dim 2
                tensordict.set(key, torch.where(flip.view(-1, *[1] * (images.dim() - 1)), images.flip(2), images))
        width = tensordict["pixels"].shape[2]
        action = tensordict["action"].clone()
        action[flip, 1] = (width - 1) - action[flip, 1]
        action[flip, 2] = torch.remainder(math.pi - action[flip, 2], 2 * math.pi)
        tensordict.set("action", action)
        if "rotation_index" in tensordict.keys():
            rot = tensordict["rotation_index"]
            mirrored = torch.remainder(self.rotations // 2 - rot, self.rotations)
            tensordict.set("rotation_index", torch.where(flip.view(-1, *[1] * (rot.dim() - 1)) & (rot >= 0), mirrored, rot))
        return tensordict

    _call = forward
