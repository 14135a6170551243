"""ResNetFC (pixelNeRF / DVR, as used by GNFactor and ManiGaussian; docs/PAPER.md §3.1): a residual MLP whose latent
code is added into the first ``combine_layer`` blocks.

x (..., d_in) [positional encoding], z (..., d_latent) [volume feature] -> (..., d_out).
lin_in(x); for block i: (+ lin_z[i](z) if i < combine_layer); x = x + fc_1(act(fc_0(act(x)))); lin_out(act(x)).
Init as the reference: fc_0 Kaiming-normal (fan in), fc_1 zeros (each block starts as the identity).
"""

from __future__ import annotations

import jax
from flax import nnx

from gem3d_jax.nn.layers import activation

__all__ = ["ResnetBlockFC", "ResNetFC"]


class ResnetBlockFC(nnx.Module):
    """x (..., dim) -> x + fc_1(act(fc_0(act(x))))."""

    def __init__(self, dim: int, *, act: str = "relu", rngs: nnx.Rngs):
        self.fc_0 = nnx.Linear(dim, dim, kernel_init=nnx.initializers.kaiming_normal(), rngs=rngs)
        self.fc_1 = nnx.Linear(dim, dim, kernel_init=nnx.initializers.zeros_init(), rngs=rngs)
        self.act_name = act

    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation(self.act_name)
        return x + self.fc_1(act(self.fc_0(act(x))))


class ResNetFC(nnx.Module):
    """Residual MLP conditioned on a latent code.

    Args: d_in, d_latent (0 = none), d_hidden (ManiGaussian 512), n_blocks (5), combine_layer (3), d_out,
      act ('relu': ManiGaussian's beta=0), out_kernel_init / out_bias_init: the output layer's initialisers
      (per output group, set by the Gaussian heads).
    Call: x (..., d_in), z (..., d_latent) or None -> (..., d_out).
    """

    def __init__(
        self,
        d_in: int,
        d_latent: int,
        d_hidden: int,
        d_out: int,
        *,
        n_blocks: int = 5,
        combine_layer: int = 3,
        act: str = "relu",
        out_kernel_init=None,
        out_bias_init=None,
        rngs: nnx.Rngs,
    ):
        self.lin_in = nnx.Linear(d_in, d_hidden, rngs=rngs)
        self.blocks = nnx.List([ResnetBlockFC(d_hidden, act=act, rngs=rngs) for _ in range(n_blocks)])
        n_z = min(combine_layer, n_blocks) if d_latent > 0 else 0
        self.lin_z = nnx.List([nnx.Linear(d_latent, d_hidden, rngs=rngs) for _ in range(n_z)])
        kw = {}
        if out_kernel_init is not None:
            kw["kernel_init"] = out_kernel_init
        if out_bias_init is not None:
            kw["bias_init"] = out_bias_init
        self.lin_out = nnx.Linear(d_hidden, d_out, rngs=rngs, **kw)
        self.act_name = act

    def __call__(self, x: jax.Array, z: jax.Array | None = None) -> jax.Array:
        h = self.lin_in(x)
        for i, block in enumerate(self.blocks):
            if z is not None and i < len(self.lin_z):
                h = h + self.lin_z[i](z)
            h = block(h)
        return self.lin_out(activation(self.act_name)(h))
