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

LEAKY_SLOPE = 0.02  # PerAct / GNFactor's `lrelu` slope (docs/PAPER.md §2.3).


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


# ------------------------------------------------------------------------------------------------------------------
# Non-overlapping 3D convolutions (kernel = stride = p) as reshape + matmul.
#
# A "patchify" conv (k = s = p, VALID) and its transpose (ConvTranspose k = s = p) touch every voxel exactly once,
# so they are exactly a space-to-depth reshape followed by one dense layer (and a dense layer followed by
# depth-to-space). XLA:CPU lowers strided 3D (transposed) convolutions and their gradients very slowly (measured on
# a 2-core CPU: ~1-2 s for a 32^3 x 16-channel batch of 2, vs milliseconds as a matmul); on GPU both forms go to
# cuBLAS / cuDNN at similar speed. The kernels keep nnx.Conv's layout (p, p, p, C_in, C_out), so weights converted
# from a PyTorch Conv3d / ConvTranspose3d load unchanged (ConvTranspose3d: permute to (p, p, p, C_in, C_out)).


def space_to_depth3d(x: jax.Array, p: int) -> jax.Array:
    """(B, X, Y, Z, C) -> (B, X/p, Y/p, Z/p, p*p*p*C), the p^3 block flattened in (i, j, k, c) order."""
    b, X, Y, Z, c = x.shape
    if X % p or Y % p or Z % p:
        raise ValueError(f"volume {(X, Y, Z)} is not divisible by the patch size {p}")
    x = x.reshape(b, X // p, p, Y // p, p, Z // p, p, c)
    x = x.transpose(0, 1, 3, 5, 2, 4, 6, 7)
    return x.reshape(b, X // p, Y // p, Z // p, p * p * p * c)


def depth_to_space3d(x: jax.Array, p: int) -> jax.Array:
    """Inverse of ``space_to_depth3d``: (B, G, G, G, p^3 C) -> (B, pG, pG, pG, C)."""
    b, X, Y, Z, pc = x.shape
    c = pc // (p * p * p)
    x = x.reshape(b, X, Y, Z, p, p, p, c).transpose(0, 1, 4, 2, 5, 3, 6, 7)
    return x.reshape(b, X * p, Y * p, Z * p, c)


class _PatchKernel(nnx.Module):
    """Shared parameters of the kernel = stride = p convolutions: kernel (p, p, p, C_in, C_out), bias (C_out,)."""

    def __init__(self, in_features: int, out_features: int, p: int, *, dtype=jnp.float32, kernel_init=None,
                 rngs: nnx.Rngs):
        init = kernel_init or nnx.initializers.lecun_normal()
        self.p, self.dtype = int(p), dtype
        self.kernel = nnx.Param(init(rngs.params(), (p, p, p, in_features, out_features)))
        self.bias = nnx.Param(jnp.zeros((out_features,)))


class PatchConv3D(_PatchKernel):
    """Conv3D with kernel = stride = p, VALID padding (PerAct's patchify), computed as space-to-depth + matmul.
    (B, D, D, D, C_in) -> (B, D/p, D/p, D/p, C_out). Same function as ``nnx.Conv(C_in, C_out, (p,)*3, strides=p,
    padding='VALID')`` with the same kernel layout."""

    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.p
        w = self.kernel[...].reshape(-1, self.kernel.shape[-1]).astype(self.dtype)
        return space_to_depth3d(x.astype(self.dtype), p) @ w + self.bias[...].astype(self.dtype)


class PatchConvTranspose3D(_PatchKernel):
    """ConvTranspose3D with kernel = stride = p, VALID: every input voxel writes its own p^3 block, i.e. a matmul
    followed by depth-to-space. (B, G, G, G, C_in) -> (B, pG, pG, pG, C_out). Kernel layout (p, p, p, C_in, C_out)
    as ``nnx.ConvTranspose``; the test checks it against ``nnx.ConvTranspose(..., strides=p, padding='VALID')``."""

    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.p
        # nnx.ConvTranspose (lax.conv_transpose without transpose_kernel) writes input voxel g's block with the
        # kernel flipped in space: y[p g + i] = x[g] W[p-1-i].
        k = self.kernel[...][::-1, ::-1, ::-1]
        cin, cout = k.shape[3], k.shape[4]
        w = k.transpose(3, 0, 1, 2, 4).reshape(cin, p * p * p * cout).astype(self.dtype)
        y = x.astype(self.dtype) @ w  # (B, G, G, G, p^3 C_out), blocks in (i, j, k, c) order
        return depth_to_space3d(y, p) + self.bias[...].astype(self.dtype)


def conv3d_same(x: jax.Array, w: jax.Array, impl: str = "auto", dilation: int = 1) -> jax.Array:
    """Stride-1 'SAME' 3D convolution, x (B, X, Y, Z, C_in), w (k, k, k, C_in, C_out) (nnx.Conv's layout).

    impl: 'lax' (``lax.conv_general_dilated``: cuDNN on GPU), 'shift' (a sum of k^3 shifted matmuls: the same
    function, 1.5-3x faster than XLA:CPU's conv for the few-channel volumes of our small presets, measured), 's2b'
    (a dilated kernel as an undilated one on the dilation^3 interleaved sub-grids, space-to-batch: the same function
    again, for convolution libraries whose dilated 3D kernels are slow; ``lax`` when dilation is 1), or 'auto' =
    'shift' on CPU, elsewhere 's2b' for a dilated kernel and 'lax' for the rest. dilation: the kernel's taps lie
    ``dilation`` voxels apart (the receptive field of a k = 3 kernel is then 2 dilation + 1 voxels per axis; 'SAME'
    keeps the shape).

    Why 's2b' on the GPU (our choice; benchmarks/bench_conv3d.py times the paths): the default policy preset's train
    step, whose flops are 71% dilated convs (XLA's cost analysis), ran at ~25 TFLOP/s on an H100, and on CPU XLA's
    own conv takes 2.6-2.9x longer dilated than undilated at equal flops, 4.2x (dilation 2) and 3.3x (dilation 4)
    longer than 's2b' (benchmarks/logs/bench_conv3d_cpu.md: batch 2, D 16, 8 channels). Whether cuDNN's dilated
    path is slow too is the GPU table of that benchmark.
    """
    if not isinstance(dilation, int) or dilation < 1:
        raise ValueError(f"dilation must be an int >= 1, got {dilation!r}")
    if impl == "auto":
        impl = "shift" if jax.default_backend() == "cpu" else ("s2b" if dilation > 1 else "lax")
    if impl == "s2b":
        return _conv3d_space_to_batch(x, w, dilation)
    if impl == "lax":
        return jax.lax.conv_general_dilated(
            x, w.astype(x.dtype), (1, 1, 1), "SAME", rhs_dilation=(dilation,) * 3,
            dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
        )
    if impl != "shift":
        raise ValueError(f"conv3d impl must be 'auto', 'lax', 'shift' or 's2b', got {impl!r}")
    k = w.shape[0]
    lo, hi = dilation * ((k - 1) // 2), dilation * (k // 2)  # XLA's SAME padding of the dilated kernel
    X, Y, Z = x.shape[1:4]
    xp = jnp.pad(x, ((0, 0), (lo, hi), (lo, hi), (lo, hi), (0, 0)))
    d = dilation
    w = w.astype(x.dtype)
    out = None
    for i in range(k):
        for j in range(k):
            for l in range(k):
                term = xp[:, d * i : d * i + X, d * j : d * j + Y, d * l : d * l + Z] @ w[i, j, l]
                out = term if out is None else out + term
    return out


def _conv3d_space_to_batch(x: jax.Array, w: jax.Array, d: int) -> jax.Array:
    """conv3d_same(x, w, 'lax', d) computed as an undilated 'SAME' conv on d^3 sub-grids (odd kernels).

    With 'SAME' padding of a dilated odd kernel, output voxel i reads i + d t (t = -(k-1)/2 .. (k-1)/2): only voxels
    of its own phase i mod d, which form a sub-grid where those taps are neighbours; the sub-grid's own zero padding
    stands for the full grid's. Each axis is zero-padded up to a multiple of d first (the padded voxels read as
    the zeros 'SAME' would pad there) and the output cropped back. x (B, X, Y, Z, C) -> (B, X, Y, Z, C_out).
    """
    k = w.shape[0]
    if d == 1 or k % 2 == 0:  # nothing to reorder / an even kernel's SAME padding is lopsided: the plain path
        return conv3d_same(x, w, "lax", d)
    b, X, Y, Z, c = x.shape
    ext = [(-n) % d for n in (X, Y, Z)]
    xp = jnp.pad(x, ((0, 0), (0, ext[0]), (0, ext[1]), (0, ext[2]), (0, 0)))
    gx, gy, gz = [(n + e) // d for n, e in zip((X, Y, Z), ext)]
    xs = (xp.reshape(b, gx, d, gy, d, gz, d, c).transpose(0, 2, 4, 6, 1, 3, 5, 7)
          .reshape(b * d ** 3, gx, gy, gz, c))
    ys = jax.lax.conv_general_dilated(xs, w.astype(x.dtype), (1, 1, 1), "SAME",
                                      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    co = ys.shape[-1]
    y = (ys.reshape(b, d, d, d, gx, gy, gz, co).transpose(0, 4, 1, 5, 2, 6, 3, 7)
         .reshape(b, gx * d, gy * d, gz * d, co))
    return y[:, :X, :Y, :Z]


class Conv3D(nnx.Module):
    """Stride-1 'SAME' 3D convolution with ``conv3d_same``'s backend choice; parameters as ``nnx.Conv``
    (kernel (k,k,k,C_in,C_out), optional bias)."""

    def __init__(self, in_features: int, out_features: int, kernel: int = 3, *, use_bias: bool = True,
                 dtype=jnp.float32, kernel_init=None, impl: str = "auto", dilation: int = 1, rngs: nnx.Rngs):
        init = kernel_init or nnx.initializers.lecun_normal()
        self.impl, self.dtype, self.dilation = impl, dtype, int(dilation)
        self.kernel = nnx.Param(init(rngs.params(), (kernel,) * 3 + (in_features, out_features)))
        self.bias = nnx.Param(jnp.zeros((out_features,))) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        y = conv3d_same(x.astype(self.dtype), self.kernel[...], self.impl, self.dilation)
        return y if self.bias is None else y + self.bias[...].astype(y.dtype)
