"""PerAct's action heads, decoding a_t from the Perceiver's output grid x_{t+1} (docs/PAPER.md §2.3, §2.5).

Translation (``TranslationHead``): the token grid (G, G, G, C) is upsampled to the voxel grid (D = G p), concatenated
with the encoder's d0 (skip), Conv3D k3 (-> C_v) + leaky ReLU = the final volume u, then Conv3D k3 (-> 1) gives one
logit per voxel, (D, D, D). Upsampling modes:
  ``'peract'``: Conv3D k=p (C -> final_dim) + lrelu -> trilinear x p -> Conv3D k=p (final_dim -> final_dim) + lrelu
               (PerAct's ``Conv3DUpsampleBlock``; at D=100 the second conv alone is ~1 TFLOP forward);
  ``'transpose'``: one transposed Conv3D k=p, stride p (C -> final_dim) + lrelu (ours; ~60x cheaper at D=100).
Three options of ours (PerAct has none; each off by default), tried against the held-out translation misses
(results/policy_learning.md: on new layouts the policy goes to the object the instruction names at chance):
  ``token_convs`` residual blocks h <- h + lrelu(Conv3D k3 (C -> C)(h)) on the token grid before upsampling: in the
    Perceiver each output token is its own query against the latents, so "the object is next to me" is a lookup
    from the token's absolute position; a convolution reads the neighbouring tokens the same way everywhere.
    Measured (tiny20, 3 blocks): it fit worse and generalised no better.
  ``lang_dim`` > 0 (``PolicyConfig.lang_film``): the full-resolution input [d0, h] is FiLM-modulated by the pooled
    instruction, x <- x (1 + gamma(l)) + beta(l), gamma and beta a linear map of l initialised to zero (the head
    starts as without it), so that a per-voxel feature (d0 sees colour) can pick the named object. Measured: the
    held-out rotation rose from 55% to 90% (the pooled features of u follow the named object), the translation not.
    The conditioning vector may also carry the proprio (``PolicyConfig.film_proprio``): the keyframe's stage.
  ``context`` > 0 (``PolicyConfig.trans_context``): the final volume u passes through that many residual blocks
    u <- u + lrelu(Conv3D k3, dilation 2^i (C_v -> C_v)(u)) before the logit conv, a full-resolution equivariant
    path reaching 2^n - 1 voxels further (n = 3: +-7, +-9 with the final and logit convs), for targets defined by
    their surroundings ("above the named object", "on the grill"). Measured with FiLM at 64x64: held-out translation 53% -> 62%, closed loop unchanged.
  ``tokens=False`` (``PolicyConfig.trans_tokens``): the full-resolution input is d0 alone, without the upsampled
    token grid: a local head, a function of the voxels within its reach (and of the FiLM vector), that cannot
    recall a training layout's answer from the Perceiver's global view of the scene. Needs FiLM (else it would
    not know the instruction). The rotation, gripper and collision heads still read x_{t+1}. Measured with FiLM +
    proprio and context 3, closed-loop success on new layouts: 86 / 28 / 76% on meat_on_grill over three seeds
    (20 tiny demonstrations, CPU; 12% with the token grid), and with ``small`` on a GPU (one seed) 48% on
    meat_on_grill and 40% on open_jar (8% and 12% with the token grid), 64% on meat_on_grill with the teacher.
    What it costs GEM3D: the distillation terms act on x_t and x_{t+1} (policy/distill.py). With the token grid the
    translation reads x_{t+1}; without it, the teacher reaches the translation only through d0, the encoder's 1x1
    convolution of the voxelised observation, which x_t is patchified from. So with ``tokens=False`` the teacher
    shapes the rotation, gripper and collision heads and leaves the translation a per-view, local function of what
    the front camera sees.
Convolutions use zero 'SAME' padding (PerAct: replicate padding; we chose zeros, the voxel grid's empty space is 0).

Rotation / gripper / collision (``ActionMLP``): features = [spatial softmax (3 C) + global max-pool (C)] of d0, of
x_{t+1} (as a grid) and of u, concatenated -> Dense 256 -> Dense final_dim -> Dense 3 x 72 + 2 + 2 logits (PerAct).
The L2 option (``action_head='l2'``) skips the translation decoder and regresses a 9-vector
[xyz normalised to [-1, 1] in the bounds (3), quaternion wxyz (4), gripper open (1), ignore collisions (1)] from the
features of d0 and x_{t+1}.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax.policy.config import FEATURE_NORMS
from gem3d_jax.policy.encoder import lrelu
from gem3d_jax.nn.layers import Conv3D, PatchConvTranspose3D
from gem3d_jax.policy.perceiver import fan_in_uniform

__all__ = ["spatial_softmax_3d", "global_max_pool", "pooled_features", "TranslationHead", "ActionMLP",
           "RunningStandardize", "L2_DIM", "FEATURE_NORMS"]

L2_DIM = 9


def spatial_softmax_3d(x: jax.Array, temperature: float = 0.01) -> jax.Array:
    """x (B, X, Y, Z, C) -> (B, 3 C): per channel, the softmax(x / temperature)-weighted mean position.

    Positions are in [-1, 1] per axis (linspace over the cells); output order [x_1..x_C, y_1..y_C, z_1..z_C].
    """
    b, nx, ny, nz, c = x.shape
    logits = (x.astype(jnp.float32) / temperature).reshape(b, nx * ny * nz, c)
    w = jax.nn.softmax(logits, axis=1)  # (B, P, C)
    gx, gy, gz = jnp.meshgrid(jnp.linspace(-1.0, 1.0, nx), jnp.linspace(-1.0, 1.0, ny), jnp.linspace(-1.0, 1.0, nz),
                              indexing="ij")
    pos = jnp.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], axis=0)  # (3, P)
    e = jnp.einsum("dp,bpc->bdc", pos, w)  # (B, 3, C)
    return e.reshape(b, 3 * c)


def global_max_pool(x: jax.Array) -> jax.Array:
    """(B, X, Y, Z, C) -> (B, C)."""
    return jnp.max(x.astype(jnp.float32), axis=(1, 2, 3))


def pooled_features(volumes: list[jax.Array], temperature: float) -> jax.Array:
    """Concatenates [spatial softmax, max-pool] of each (B, X, Y, Z, C_i) volume -> (B, sum 4 C_i)."""
    feats = []
    for v in volumes:
        feats += [spatial_softmax_3d(v, temperature), global_max_pool(v)]
    return jnp.concatenate(feats, axis=-1)


def _residual_convs(convs, x: jax.Array) -> jax.Array:
    """x <- x + lrelu(conv(x)) for each conv in turn (the head's ``token_convs`` and ``context`` blocks)."""
    for conv in convs:
        x = x + lrelu(conv(x))
    return x


class TranslationHead(nnx.Module):
    """(x grid (B, G, G, G, C), d0 (B, D, D, D, C_v)) -> (logits (B, D, D, D) float32, u (B, D, D, D, C_v))."""

    def __init__(self, token_dim: int, voxel_dim: int, final_dim: int, patch: int, upsample: str = "peract", *,
                 token_convs: int = 0, lang_dim: int = 0, context: int = 0, tokens: bool = True, dtype=jnp.float32,
                 conv_impl: str = "auto", rngs: nnx.Rngs):
        if upsample not in ("peract", "transpose", "conv_transpose"):
            raise ValueError(f"upsample must be 'peract', 'transpose' or 'conv_transpose', got {upsample!r}")
        for name, v in (("token_convs", token_convs), ("lang_dim", lang_dim), ("context", context)):
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        if not tokens and (token_convs or not lang_dim):
            raise ValueError(f"a head without the token grid (tokens=False) needs lang_dim > 0 (FiLM) and no "
                             f"token_convs, got lang_dim={lang_dim!r}, token_convs={token_convs!r}")
        self.patch, self.upsample, self.tokens = int(patch), upsample, bool(tokens)
        self.token_convs = nnx.List([Conv3D(token_dim, token_dim, 3, dtype=dtype, kernel_init=fan_in_uniform,
                                            impl=conv_impl, rngs=rngs) for _ in range(token_convs)])
        k = (patch,) * 3
        in_dim = voxel_dim + (final_dim if tokens else 0)
        if not tokens:
            self.up_a = self.up_b = self.up_c = self.up_t = None
        elif upsample == "peract":
            self.up_a = nnx.Conv(token_dim, final_dim, k, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
            self.up_b = nnx.Conv(final_dim, final_dim, k, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
        else:
            # 'conv_transpose' (ours): PerAct's first up-conv stays, on the token grid (k = 3: each token sees its 26
            # neighbours, i.e. +-p voxels of context, at G^3 cost), the rest is the transposed conv
            self.up_c = (Conv3D(token_dim, token_dim, 3, dtype=dtype, kernel_init=fan_in_uniform, impl=conv_impl,
                                 rngs=rngs)
                         if upsample == "conv_transpose" else None)
            # ConvTranspose k = s = p as matmul + depth-to-space (same function; fast on XLA:CPU too)
            self.up_t = PatchConvTranspose3D(token_dim, final_dim, patch, dtype=dtype, kernel_init=fan_in_uniform,
                                             rngs=rngs)
        # full-resolution convs: layers.Conv3D (conv3d_same: shifted matmuls on CPU, XLA's conv elsewhere, dilated
        # ones on interleaved sub-grids; conv_impl picks one; the same function)
        self.final = Conv3D(in_dim, voxel_dim, 3, dtype=dtype, kernel_init=fan_in_uniform, impl=conv_impl, rngs=rngs)
        self.context = nnx.List([Conv3D(voxel_dim, voxel_dim, 3, dtype=dtype, kernel_init=fan_in_uniform,
                                        dilation=2 ** i, impl=conv_impl, rngs=rngs) for i in range(context)])
        self.trans = Conv3D(voxel_dim, 1, 3, dtype=dtype, kernel_init=fan_in_uniform, impl=conv_impl, rngs=rngs)
        z = nnx.initializers.zeros_init()
        self.film = (nnx.Linear(lang_dim, 2 * in_dim, kernel_init=z, bias_init=z, rngs=rngs)
                     if lang_dim else None)

    def __call__(self, x_grid: jax.Array, d0: jax.Array, lang: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """lang (B, lang_dim): FiLM's conditioning vector, the pooled instruction [+ proprio] (required iff the head
        was built with ``lang_dim``). x_grid is not read by a head built with ``tokens=False``."""
        if (lang is None) != (self.film is None):
            raise ValueError("the translation head's FiLM needs lang (B, lang_dim) iff it was built with lang_dim > 0")
        x = self._upsampled_tokens(x_grid, d0) if self.tokens else d0
        if self.film is not None:
            gamma, beta = jnp.split(self.film(lang.astype(jnp.float32)).astype(x.dtype), 2, axis=-1)
            x = x * (1.0 + gamma[:, None, None, None, :]) + beta[:, None, None, None, :]
        u = lrelu(self.final(x))
        u = _residual_convs(self.context, u)
        logits = self.trans(u)[..., 0].astype(jnp.float32)
        return logits, u

    def _upsampled_tokens(self, x_grid: jax.Array, d0: jax.Array) -> jax.Array:
        """[d0, the token grid upsampled to D^3] (B, D, D, D, C_v + final_dim)."""
        b, g = x_grid.shape[0], x_grid.shape[1]
        D = g * self.patch
        x_grid = _residual_convs(self.token_convs, x_grid)
        if self.upsample == "peract":
            h = lrelu(self.up_a(x_grid))
            h = jax.image.resize(h, (b, D, D, D, h.shape[-1]), method="trilinear")
            h = lrelu(self.up_b(h))
        else:
            h = x_grid if self.up_c is None else lrelu(self.up_c(x_grid))
            h = lrelu(self.up_t(h))
        return jnp.concatenate([d0.astype(h.dtype), h], axis=-1)


class RunningStandardize(nnx.Module):
    """Per-feature standardisation with running statistics: (x - mean) / sqrt(var + eps), x (B, F) -> (B, F).

    The statistics are not learned: with ``update=True`` (the train step) the batch's mean and variance are merged
    into them first, as a cumulative average over the first ``1 / (1 - momentum)`` updates and an exponential moving
    average after that; without (inference) the stored ones are used, so a batch of one acts like any other. No
    gradient flows into the statistics. (The running normaliser of RL observations, e.g. Brax's; not BatchNorm,
    whose batch statistics at the paper's batch size of 1 would be meaningless.)
    """

    def __init__(self, num_features: int, momentum: float = 0.99, eps: float = 1e-6):
        self.momentum, self.eps = float(momentum), float(eps)
        self.mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.count = nnx.BatchStat(jnp.zeros((), jnp.float32))

    def __call__(self, x: jax.Array, update: bool = False) -> jax.Array:
        x = x.astype(jnp.float32)
        if update:
            xs = jax.lax.stop_gradient(x)
            n = self.count[...] + 1.0
            w = jnp.maximum(1.0 / n, 1.0 - self.momentum)  # cumulative average first, then EMA
            bm, bv = jnp.mean(xs, axis=0), jnp.var(xs, axis=0)
            m_old = self.mean[...]
            m_new = m_old + w * (bm - m_old)
            # the variance around the new mean of (old population, weight 1 - w) and (batch, weight w)
            v_new = (1 - w) * (self.var[...] + (m_old - m_new) ** 2) + w * (bv + (bm - m_new) ** 2)
            v_new = jnp.where(n == 1.0, bv, v_new)
            self.mean[...], self.var[...], self.count[...] = m_new, v_new, n
        return (x - self.mean[...]) / jnp.sqrt(self.var[...] + self.eps)


class ActionMLP(nnx.Module):
    """features (B, F) -> (B, out_dim): Dense hidden + lrelu -> Dense final_dim + lrelu -> Dense out_dim (PerAct).

    norm (ours; PerAct has none): 'layer' = a LayerNorm over the features; 'running' = :class:`RunningStandardize`
    (each feature standardised over samples). The pooled features vary little between scenes relative to their
    size (max-pools of activations that are large everywhere, spatial-softmax positions that move by a few
    hundredths of the box): measured on the tiny preset, an MLP on the raw features of a trained policy learns only
    the label prior of the rotation and gripper heads in 600 steps, on the same features standardised over samples
    it fits 88% / 95% of them (results/policy_learning.md).
    """

    def __init__(self, feat_dim: int, hidden: int, final_dim: int, out_dim: int, *, norm: str = "none",
                 dtype=jnp.float32, rngs: nnx.Rngs):
        if norm not in FEATURE_NORMS:
            raise ValueError(f"norm must be one of {FEATURE_NORMS}, got {norm!r}")
        self.norm_kind = norm
        self.norm = (nnx.LayerNorm(feat_dim, epsilon=1e-5, dtype=jnp.float32, rngs=rngs) if norm == "layer"
                     else RunningStandardize(feat_dim) if norm == "running" else None)
        self.fc0 = nnx.Linear(feat_dim, hidden, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
        self.fc1 = nnx.Linear(hidden, final_dim, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
        self.out = nnx.Linear(final_dim, out_dim, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)

    def __call__(self, feats: jax.Array, update_stats: bool = False) -> jax.Array:
        if self.norm_kind == "running":
            feats = self.norm(feats, update=update_stats)
        elif self.norm is not None:
            feats = self.norm(feats.astype(jnp.float32))
        return self.out(lrelu(self.fc1(lrelu(self.fc0(feats))))).astype(jnp.float32)
