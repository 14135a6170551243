"""Shallow fusion 3D U-Net on channels-last volumes (B, D, D, D, C) -> (B, D, D, D, out_channels).

Template: GNFactor / ManiGaussian's ``MultiLayer3DEncoderShallow`` (docs/PAPER.md §2.3): channels [8, 16, 32, 64],
a stride-1 block at full resolution, then per level a stride-2 block and a stride-1 block, additive skips on
the way up and a final 1x1x1 convolution to 128 channels. Differences (our choices, paper: U-Net not given):
- up-sampling is ``jax.image.resize`` (nearest or trilinear) to the skip's exact spatial shape followed by a
  3x3x3 convolution, instead of ConvTranspose3d (slow and badly tuned on GPU, docs/ARCHITECTURE.md §5.2).
  Resizing to the skip's shape makes any D work: 100 -> 50 -> 25 -> 13 -> 25 -> 50 -> 100, and 20 -> 10 -> 5 -> 3 -> 5 -> 10 -> 20,
  no padding or cropping needed.
- GroupNorm + leaky ReLU (0.02) instead of InPlaceABN (batch norm): no running statistics, works at batch 1.
"""

from __future__ import annotations

from typing import Sequence

import jax
from flax import nnx

from gem3d_jax.nn.layers import Conv3D, activation, group_norm

__all__ = ["ConvBlock3D", "UNet3D"]


class ConvBlock3D(nnx.Module):
    """Conv3d (k, stride, SAME, no bias) -> GroupNorm -> activation. x: (B, D, D, D, Cin) -> (B, D', D', D', Cout),
    D' = ceil(D / stride)."""

    def __init__(
        self, cin: int, cout: int, *, kernel: int = 3, stride: int = 1, groups: int = 4, act: str = "lrelu",
        rngs: nnx.Rngs,
    ):
        if stride == 1:  # layers.Conv3D: the same conv, computed as shifted matmuls on CPU (faster there)
            self.conv = Conv3D(cin, cout, kernel, use_bias=False, rngs=rngs)
        else:
            self.conv = nnx.Conv(cin, cout, (kernel,) * 3, strides=(stride,) * 3, padding="SAME", use_bias=False,
                                 rngs=rngs)
        self.norm = group_norm(cout, groups, rngs=rngs)
        self.act_name = act

    def __call__(self, x: jax.Array) -> jax.Array:
        return activation(self.act_name)(self.norm(self.conv(x)))


class UNet3D(nnx.Module):
    """Fusion 3D U-Net.

    Args:
      in_channels: input channels (10 occupancy + C feature channels for GEM3D's fusion).
      channels: widths per level, finest first; len(channels) - 1 down-sampling steps (default 3).
      out_channels: width of the output volume F (paper: 128).
      upsample: 'nearest' or 'trilinear' (jax.image.resize 'linear').
      groups: GroupNorm groups (a divisor of each width is used).
    Call: x (B, D, D, D, in_channels) -> (B, D, D, D, out_channels); any D >= 1.
    """

    def __init__(
        self,
        in_channels: int,
        channels: Sequence[int] = (8, 16, 32, 64),
        out_channels: int = 128,
        *,
        upsample: str = "trilinear",
        groups: int = 4,
        rngs: nnx.Rngs,
    ):
        if upsample not in ("nearest", "trilinear"):
            raise ValueError(f"upsample must be 'nearest' or 'trilinear', got {upsample!r}")
        channels = tuple(int(c) for c in channels)
        if len(channels) < 1:
            raise ValueError(f"channels must be non-empty, got {channels}")
        self.upsample = upsample
        self.stem = ConvBlock3D(in_channels, channels[0], groups=groups, rngs=rngs)
        downs, down_res, ups = [], [], []
        for i in range(1, len(channels)):
            downs.append(ConvBlock3D(channels[i - 1], channels[i], stride=2, groups=groups, rngs=rngs))
            down_res.append(ConvBlock3D(channels[i], channels[i], groups=groups, rngs=rngs))
        for i in range(len(channels) - 1, 0, -1):
            ups.append(ConvBlock3D(channels[i], channels[i - 1], groups=groups, rngs=rngs))
        self.downs = nnx.List(downs)
        self.down_res = nnx.List(down_res)
        self.ups = nnx.List(ups)
        self.head = nnx.Conv(channels[0], out_channels, (1, 1, 1), rngs=rngs)

    def _resize(self, x: jax.Array, spatial: tuple[int, int, int]) -> jax.Array:
        method = "nearest" if self.upsample == "nearest" else "linear"
        return jax.image.resize(x, (x.shape[0], *spatial, x.shape[-1]), method=method)

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 5:
            raise ValueError(f"UNet3D expects (B, D, D, D, C), got shape {x.shape}")
        h = self.stem(x)
        skips = [h]
        for down, res in zip(self.downs, self.down_res):
            h = res(down(h))
            skips.append(h)
        skips.pop()  # the coarsest level is h itself
        for up in self.ups:
            skip = skips.pop()
            h = up(self._resize(h, skip.shape[1:4])) + skip
        return self.head(h)
