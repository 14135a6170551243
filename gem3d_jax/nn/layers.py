"""Small building blocks shared by the networks: activations, MLPs, a residual MLP, GroupNorm for volumes,
and the NeRF-style positional encoding.

Every module here acts on the last axis and accepts any number of leading axes (batch, points, ...).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = [
    "activation",
    "MLP",
    "MLPRes",
    "MLP_Res",
    "group_norm",
    "positional_encoding",
    "pe_dim",
    "zeros_init",
    "scaled_init",
    "count_params",
]

LEAKY_SLOPE = 0.02  # PerAct / GNFactor's `lrelu` slope (lineage §2.3).


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Elementwise activation by name: 'relu', 'gelu' (exact erf form), 'gelu_tanh', 'silu', 'lrelu' (slope 0.02),
    'tanh', 'identity'. Raises KeyError naming an unknown one."""
    table: dict[str, Callable[[jax.Array], jax.Array]] = {
        "relu": jax.nn.relu,
        "gelu": lambda x: jax.nn.gelu(x, approximate=False),
        "gelu_tanh": lambda x: jax.nn.gelu(x, approximate=True),
        "silu": jax.nn.silu,
        "lrelu": lambda x: jax.nn.leaky_relu(x, LEAKY_SLOPE),
        "tanh": jnp.tanh,
        "identity": lambda x: x,
    }
    if name not in table:
        raise KeyError(f"unknown activation {name!r}; known: {sorted(table)}")
    return table[name]


def zeros_init():
    """Initializer returning zeros (used for residual branches that start as identity)."""
    return nnx.initializers.zeros_init()


def scaled_init(gain: float):
    """LeCun-normal initializer scaled by ``gain`` (gain 0 -> zeros). Used for output heads whose
    initial outputs should be dominated by their biases (Splatter Image / ManiGaussian convention)."""
    base = nnx.initializers.lecun_normal()

    def init(key, shape, dtype=jnp.float32):
        return base(key, shape, dtype) * gain

    return init


class MLP(nnx.Module):
    """Stack of Linear layers with an activation between them and none after the last.

    in_features -> hidden[0] -> ... -> hidden[-1] -> out_features. ``final_kernel_init`` / ``final_bias_init``
    set the last layer's initialisation (e.g. zeros for an output that must start at its bias).
    x: (..., in_features) -> (..., out_features).
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        *,
        act: str = "relu",
        final_kernel_init=None,
        final_bias_init=None,
        rngs: nnx.Rngs,
    ):
        dims = [in_features, *hidden, out_features]
        layers = []
        for i in range(len(dims) - 1):
            last = i == len(dims) - 2
            kw = {}
            if last and final_kernel_init is not None:
                kw["kernel_init"] = final_kernel_init
            if last and final_bias_init is not None:
                kw["bias_init"] = final_bias_init
            layers.append(nnx.Linear(dims[i], dims[i + 1], rngs=rngs, **kw))
        self.layers = nnx.List(layers)
        self.act_name = act

    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation(self.act_name)
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1:
                x = act(x)
        return x


class MLPRes(nnx.Module):
    """Residual two-layer MLP (SnowflakeNet's MLP_Res): y = fc2(act(fc1(x))) + shortcut(x).

    The shortcut is a Linear when in_features != out_features and the identity otherwise.
    x: (..., in_features) -> (..., out_features).
    """

    def __init__(self, in_features: int, hidden: int, out_features: int, *, act: str = "relu", rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(in_features, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, out_features, rngs=rngs)
        self.shortcut = nnx.Linear(in_features, out_features, rngs=rngs) if in_features != out_features else None
        self.act_name = act

    def __call__(self, x: jax.Array) -> jax.Array:
        y = self.fc2(activation(self.act_name)(self.fc1(x)))
        return y + (self.shortcut(x) if self.shortcut is not None else x)


MLP_Res = MLPRes  # SnowflakeNet's name


def _num_groups(channels: int, groups: int) -> int:
    """Largest divisor of ``channels`` that is <= ``groups`` (so any channel count works)."""
    g = max(1, min(groups, channels))
    while channels % g:
        g -= 1
    return g


def group_norm(channels: int, groups: int, *, rngs: nnx.Rngs) -> nnx.GroupNorm:
    """GroupNorm over channels-last inputs (..., C) with ``min(groups, C)`` groups (a divisor of C).

    Statistics are over all non-batch axes (the spatial axes and the channels of a group), so it needs no
    running statistics and works at batch size 1 (the paper's pretraining batch)."""
    return nnx.GroupNorm(channels, num_groups=_num_groups(channels, groups), epsilon=1e-5, rngs=rngs)


def pe_dim(in_dims: int, num_freqs: int, include_input: bool = True) -> int:
    """Output width of :func:`positional_encoding`."""
    return in_dims * (2 * num_freqs + (1 if include_input else 0))


def positional_encoding(
    x: jax.Array, num_freqs: int = 6, freq_factor: float = 1.5, include_input: bool = True
) -> jax.Array:
    """NeRF/pixelNeRF positional encoding: [x, sin(f_i x), cos(f_i x)] with f_i = freq_factor * 2**i.

    x: (..., d) -> (..., d * (2 * num_freqs + include_input)). ManiGaussian / GNFactor use 6 frequencies
    with factor 1.5 on canonical [0, 1] coordinates (39 dims for d = 3)."""
    freqs = freq_factor * (2.0 ** jnp.arange(num_freqs, dtype=x.dtype))
    xf = x[..., None, :] * freqs[:, None]  # (..., F, d)
    enc = jnp.concatenate([jnp.sin(xf), jnp.cos(xf)], axis=-2).reshape(*x.shape[:-1], -1)
    return jnp.concatenate([x, enc], axis=-1) if include_input else enc


def count_params(module: nnx.Module, filt=nnx.Param) -> int:
    """Number of scalar parameters of ``module`` selected by the NNX filter ``filt``."""
    state = nnx.state(module, filt)
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(state)))
