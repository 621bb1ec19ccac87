"""The paper's fully convolutional Q-network.

Encoder: 4 convolutions of 32 filters 5x5, strides 2, 2, 2, 1 (ReLU). Decoder: 2 convolutions of
32 filters 3x3 interleaved with x2 bilinear upsampling, a third upsampling, then a 1x1 projection to
``out_channels`` heatmaps (the paper does not name its output layer; a 1x1 projection is the
minimal one). The projection and the third upsampling commute, and the forward pass projects
first: it then upsamples ``out_channels`` maps at full size instead of 32 feature maps. The
strides make the output exactly as large as an input whose sides are multiples of 8, and heatmap
pixel k then reads the features of input pixel k. Other inputs are padded at the
bottom and right (edge pixels repeated) to the next multiple of 8 and the heatmaps cropped back:
resizing them instead would stretch each map against the image by up to 8/S, a position-dependent
offset that convolutions cannot learn. :class:`~foldrl.agent.action_grid.GridGeometry` makes every canvas
a multiple of 8, so no padding happens there.
Heatmap pixel k reads input pixels k-50 .. k+43 (``FCNLayers.receptive_field``, the worst case
over the stride-8 phases): a window of the input whose origin lies on the stride-8 lattice gives
the same heatmap at every pixel that far from the window's cut edges, which is what lets
:class:`~foldrl.agent.qfunction.PixelQ` run the network on the fabric's part of a canvas only.
``dilation`` d > 1 dilates the last encoder convolution (on the stride-8 features) and widens that
reach by 16(d-1) px on each side with the same weights: at a finer camera resolution the unit fold
spans more pixels, and a pick pixel then still sees where its fold puts the cloth.
``out_channels`` is 1 for the scaled method and the number of distances for the no-scale ablation.
Under bf16 autocast the last upsampling and the head run in fp32, so the heatmaps do not tie.

``FoldFCN`` is a ``tensordict.nn.TensorDictModule`` around the convolutions (:class:`FCNLayers`): it reads ``"q_input"`` (``[B, 6, H, W]``, the observation and
goal channels in the canvas frame of one rotation/scale bin) and writes ``"q_heatmaps"``
(``[B, out_channels, H, W]``), so it composes with ``TensorDictSequential`` and TorchRL's
functional calls. :class:`~foldrl.agent.qfunction.PixelQ` runs it over the bins of an action grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F

__all__ = ["FoldFCN", "FoldFCNEnsemble", "FCNLayers", "MeanOfFCNs", "check_dilation"]


def check_dilation(dilation) -> None:
    """Refuse a dilation of the last encoder convolution that is not a whole number >= 1."""
    if isinstance(dilation, bool) or not isinstance(dilation, int) or dilation < 1:
        raise ValueError(f"dilation must be a whole number >= 1, got {dilation!r}")


class FCNLayers(nn.Module):
    """The convolutions on tensors: ``[B, in_channels, H, W]`` -> ``[B, out_channels, H, W]``."""

    stride = 8

    def __init__(self, in_channels: int = 6, out_channels: int = 1, width: int = 32, dilation: int = 1) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1 or width < 1:
            raise ValueError(f"channels must be >= 1, got in={in_channels}, out={out_channels}, width={width}")
        check_dilation(dilation)
        self.in_channels, self.out_channels, self.dilation = in_channels, out_channels, dilation
        # input pixels before / after heatmap pixel k that it reads (tests measure it)
        self.receptive_field = (50 + 16 * (dilation - 1), 43 + 16 * (dilation - 1))
        self.encoder = nn.ModuleList(
            [
                nn.Conv2d(in_channels, width, 5, stride=2, padding=2),
                nn.Conv2d(width, width, 5, stride=2, padding=2),
                nn.Conv2d(width, width, 5, stride=2, padding=2),
                nn.Conv2d(width, width, 5, stride=1, padding=2 * dilation, dilation=dilation),
            ]
        )
        self.decoder = nn.ModuleList([nn.Conv2d(width, width, 3, padding=1), nn.Conv2d(width, width, 3, padding=1)])
        self.head = nn.Conv2d(width, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"q_input must be [B, {self.in_channels}, H, W], got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        pad_h, pad_w = -h % 8, -w % 8
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        for conv in self.encoder:
            x = F.relu(conv(x))
        for conv in self.decoder:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = F.relu(conv(x))
        # the head and the last upsampling in fp32 even under bf16 autocast: bf16 keeps 8 bits of
        # mantissa, so Q-values near 1 would fall on steps of 1/128 and tie over dozens of pixels at
        # the max, a tie the greedy pick would break by raster order, centimetres off the peak.
        # The 1x1 head is affine and bilinear weights sum to one, so projecting before the last
        # upsampling gives the same maps and upsamples out_channels maps instead of 32
        with torch.autocast(x.device.type, enabled=False):
            x = self.head(x.to(self.head.weight.dtype))
            return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)[..., :h, :w]


class MeanOfFCNs(nn.Module):
    """Several :class:`FCNLayers` of one shape as one: ``[B, in, H, W]`` -> the mean of their heatmaps.
    The members run one after another on the same input."""

    def __init__(self, members: Sequence[FCNLayers]) -> None:
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two networks, got {len(members)}")
        shapes = [(m.in_channels, m.out_channels, m.dilation) for m in members]
        for i, shape in enumerate(shapes[1:], start=1):
            if shape != shapes[0]:
                raise ValueError(f"ensemble member {i} has (in, out, dilation) {shape}, member 0 {shapes[0]}")
        self.members = nn.ModuleList(members)
        first = members[0]
        self.in_channels, self.out_channels, self.dilation = first.in_channels, first.out_channels, first.dilation
        self.receptive_field = first.receptive_field

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(dim=0)


class FoldFCN(TensorDictModule):
    """The paper's FCN as a TensorDict module: ``q_input`` -> ``q_heatmaps``."""

    def __init__(self, in_channels: int = 6, out_channels: int = 1, width: int = 32, dilation: int = 1) -> None:
        super().__init__(FCNLayers(in_channels, out_channels, width, dilation), in_keys=["q_input"], out_keys=["q_heatmaps"])

    @property
    def dilation(self) -> int:
        return self.module.dilation

    @property
    def receptive_field(self) -> tuple[int, int]:
        return self.module.receptive_field

    @property
    def in_channels(self) -> int:
        return self.module.in_channels

    @property
    def out_channels(self) -> int:
        return self.module.out_channels

    @property
    def size(self) -> int:
        """How many trained networks' heatmaps it gives (their mean): 1 here."""
        return 1


class FoldFCNEnsemble(FoldFCN):
    """Trained :class:`FoldFCN` s of one shape (e.g. runs of one recipe with other training seeds) as one
    network whose heatmaps are the mean of theirs: Q-values averaged before the greedy argmax, so
    that the choices of runs that differ by their seed count alike (an output ensemble; unlike a
    weight average it needs no shared training run)."""

    def __init__(self, members: Sequence[FoldFCN]) -> None:
        TensorDictModule.__init__(self, MeanOfFCNs([m.module for m in members]), in_keys=["q_input"],
                                  out_keys=["q_heatmaps"])

    @property
    def size(self) -> int:
        return len(self.module.members)
