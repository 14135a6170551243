"""Observation -> tokens: the policy's voxel encoder (PerAct style, freshly initialised) and the sequence builder.

Fresh encoder (``VoxelEncoder``), per scene:
  front-view points (H, W, 3) world metres + rgb (H, W, 3) in [0, 1] + valid (H, W)
  -> crop to the scene bounds -> PerAct's 10-channel occupancy volume (D, D, D, 10)
     [ours, ``PolicyConfig.voxel_moments``: + 6 channels of the points' spread inside each voxel (D, D, D, 16)]
  -> Conv3D 1x1 (10 -> C_v) + leaky ReLU = d0 (D, D, D, C_v)            [PerAct: C_v = im_channels = 64]
  -> Conv3D k=p, stride p (C_v -> C_v) + leaky ReLU = token grid (G, G, G, C_v), G = D / p   [paper: 100/5 = 20]

Pretrain-finetune encoder (``ExtractorEncoder``): the pretrained ``Extractor3D`` itself, trained end to end:
  F (D, D, D, 128) -> patchify_mean to (G, G, G, 128) -> Linear to C_v = tokens; d0 = Conv 1x1 (128 -> C_v)(F).

Sequence (``ObservationEncoder``): proprio (4,) [+ 2 n Fourier features of its time, ``proprio_features``]
-> Dense(4 [+ 2 n] -> C_v) + leaky ReLU, tiled over the G^3 tokens and
concatenated (token width C = 2 C_v, PerAct's ``input_dim_before_seq``); L language tokens are prepended and a
learned positional encoding (L + G^3, C) is added to the whole sequence (PerAct's ``lang_fusion_type='seq'``).

Activations: leaky ReLU with slope 0.02 and no normalisation, as PerAct (``helpers/network_utils.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.nn.layers import PatchConv3D
from gem3d_jax.policy.perceiver import fan_in_uniform

__all__ = ["LRELU_SLOPE", "lrelu", "voxelize_batch", "VoxelEncoder", "ExtractorEncoder", "ObservationEncoder", "proprio_features",
           "patchify_mean_batch"]

LRELU_SLOPE = 0.02


def lrelu(x: jax.Array) -> jax.Array:
    """PerAct's activation: leaky ReLU, negative slope 0.02."""
    return jax.nn.leaky_relu(x, LRELU_SLOPE)


def voxelize_batch(rgb: jax.Array, points: jax.Array, valid: jax.Array, bounds: np.ndarray, D: int, *,
                   moments: bool = False) -> jax.Array:
    """rgb (B, H, W, 3) [0, 1], points (B, H, W, 3) world metres, valid (B, H, W) bool -> (B, D, D, D, 10), or
    (B, D, D, D, 16) with ``moments``: PerAct's 10 channels, then the in-voxel spread of the points
    (``geometry.point_moments``, 6 channels; ``PolicyConfig.voxel_moments``).

    Pixels outside the scene bounds are cropped (masked) here, so callers need not crop first.
    """
    b = points.shape[0]
    pts = points.reshape(b, -1, 3).astype(jnp.float32)
    col = rgb.reshape(b, -1, 3).astype(jnp.float32)
    m = valid.reshape(b, -1).astype(bool) & geo.in_bounds(pts, bounds)
    bnd = jnp.asarray(bounds, jnp.float32)
    vol = jax.vmap(lambda p, c, k: geo.occupancy_volume(p, c, k, bnd, D))(pts, col, m)
    if moments:
        vol = jnp.concatenate([vol, jax.vmap(lambda p, k: geo.point_moments(p, k, bnd, D))(pts, m)], -1)
    return vol


def patchify_mean_batch(volume: jax.Array, p: int) -> jax.Array:
    """(B, D, D, D, C) -> (B, D/p, D/p, D/p, C) by average pooling over p^3 blocks (``geometry.patchify_mean``)."""
    return jax.vmap(lambda v: geo.patchify_mean(v, p))(volume)


class VoxelEncoder(nnx.Module):
    """PerAct's fresh voxel encoder. (rgb, points, valid) batched -> (d0 (B,D,D,D,C_v), grid (B,G,G,G,C_v))."""

    def __init__(self, D: int, patch: int, bounds: np.ndarray, voxel_dim: int, in_channels: int = 10, *,
                 token_norm: bool = False, moments: bool = False, dtype=jnp.float32, rngs: nnx.Rngs):
        self.D, self.patch = int(D), int(patch)
        self.bounds = geo.flat_bounds(bounds)  # static: 6 numbers
        self.moments = bool(moments)  # + 6 channels of the points' in-voxel spread (voxelize_batch)
        self.pre = nnx.Conv(in_channels + 6 * self.moments, voxel_dim, (1, 1, 1), dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
        # paper: "patchify", PerAct Conv3D k=5 s=5; we use k=s=p with VALID padding (D must be divisible by p).
        # (a k = s = p conv computed as space-to-depth + matmul: the same function, fast on XLA:CPU too)
        self.patchify = PatchConv3D(voxel_dim, voxel_dim, patch, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)
        # token_norm (ours; PerAct has none): a LayerNorm over each patch token's channels. An occupancy grid is
        # sparse (a 32x32 view fills ~3% of a 32^3 grid), so at init a token's scene content is ~1e-3 of the
        # N(0, 1) positional encoding added to it; normalising the token lets the content be seen from step 0.
        self.token_norm = nnx.LayerNorm(voxel_dim, epsilon=1e-5, dtype=jnp.float32, rngs=rngs) if token_norm else None

    def __call__(self, rgb: jax.Array, points: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
        vol = voxelize_batch(rgb, points, valid, geo.bounds_array(self.bounds), self.D, moments=self.moments)
        d0 = lrelu(self.pre(vol))
        grid = lrelu(self.patchify(d0))
        if self.token_norm is not None:
            grid = self.token_norm(grid.astype(jnp.float32)).astype(grid.dtype)
        return d0, grid


class ExtractorEncoder(nnx.Module):
    """Pretrain-finetune ablation: the pretrained 3D extractor is the encoder, fine-tuned end to end.

    ``extractor(rgb, points, valid) -> (F (B, D, D, D, C_f), aux)``. Returns d0 = lrelu(Conv1x1(F)) (B,D,D,D,C_v)
    and grid = lrelu(Linear(patchify_mean(F))) (B, G, G, G, C_v).
    """

    def __init__(self, extractor: nnx.Module, D: int, patch: int, feat_dim: int, voxel_dim: int, *,
                 dtype=jnp.float32, rngs: nnx.Rngs):
        self.D, self.patch, self.feat_dim = int(D), int(patch), int(feat_dim)
        self.extractor = extractor
        self.d0_proj = nnx.Conv(feat_dim, voxel_dim, (1, 1, 1), dtype=dtype, kernel_init=fan_in_uniform,
                                rngs=rngs)
        self.tok_proj = nnx.Linear(feat_dim, voxel_dim, dtype=dtype, kernel_init=fan_in_uniform, rngs=rngs)

    def __call__(self, rgb: jax.Array, points: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
        F, _ = self.extractor(rgb, points, valid)
        if F.shape[1:] != (self.D,) * 3 + (self.feat_dim,):
            raise ValueError(f"the extractor's volume is {tuple(F.shape[1:])}, the policy expects "
                             f"{(self.D,) * 3 + (self.feat_dim,)} (PolicyConfig.D, teacher_dim)")
        d0 = lrelu(self.d0_proj(F))
        grid = lrelu(self.tok_proj(patchify_mean_batch(F, self.patch)))
        return d0, grid


FOURIER_FREQS = 4


def proprio_features(proprio: jax.Array, time_features: int) -> jax.Array:
    """proprio (B, 4) = [gripper_open, finger_l, finger_r, t] -> (B, 4 + 2 n): with n = ``time_features`` > 0, sin and
    cos of pi 2^j t for j < n follow (PolicyConfig.time_features). With PerAct's t = (1 - k / 24) * 2 - 1, keyframe
    k and k + 1 differ by 0.083 in t but by 2^j * 0.26 rad in the j-th pair (n = 4: up to 2.1 rad)."""
    proprio = proprio.astype(jnp.float32)
    if time_features <= 0:
        return proprio
    f = jnp.pi * (2.0 ** jnp.arange(time_features, dtype=jnp.float32))
    a = proprio[..., -1:] * f
    return jnp.concatenate([proprio, jnp.sin(a), jnp.cos(a)], axis=-1)


def token_fourier_features(grid: int, num_freqs: int = FOURIER_FREQS) -> jax.Array:
    """(G^3, 3 * 2 * num_freqs) sin / cos of pi 2^k u for the token centres u in [-1, 1]^3 (C-order over x, y, z)."""
    c = (jnp.arange(grid, dtype=jnp.float32) + 0.5) / grid * 2.0 - 1.0
    u = jnp.stack(jnp.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)  # (T, 3)
    ang = u[:, :, None] * (jnp.pi * 2.0 ** jnp.arange(num_freqs, dtype=jnp.float32))  # (T, 3, F)
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], -1).reshape(u.shape[0], -1)


class ObservationEncoder(nnx.Module):
    """Builds the Perceiver's input sequence.

    Call: rgb (B,H,W,3), points (B,H,W,3), valid (B,H,W), proprio (B,4), lang_ids (B,L) int32, lang_mask (B,L)
      -> dict(d0 (B,D,D,D,C_v), x_t (B,T,C) the token grid before language/positions (GEM3D's x_t),
              seq (B,L+T,C) with positions added, seq_mask (B,L+T) bool, lang (B,C) the mean of the valid language
              tokens before positions (the translation head's FiLM input, ``PolicyConfig.lang_film``)), T = G^3,
              C = 2 C_v.
    """

    def __init__(self, volume_encoder: nnx.Module, language: nnx.Module, *, grid: int, voxel_dim: int,
                 proprio_dim: int, lang_len: int, pos_init_std: float = 1.0, pos_encoding: str = "learned",
                 time_features: int = 0, dtype=jnp.float32, rngs: nnx.Rngs):
        self.volume = volume_encoder
        self.language = language
        self.grid, self.lang_len = int(grid), int(lang_len)
        token_dim = 2 * voxel_dim
        self.time_features = int(time_features)
        self.proprio = nnx.Linear(proprio_dim + 2 * self.time_features, voxel_dim, dtype=dtype,
                                  kernel_init=fan_in_uniform, rngs=rngs)
        # PerAct: learnable positional encoding over the whole sequence, ~N(0, 1) (pos_init_std = 1).
        self.pos = nnx.Param(pos_init_std * jax.random.normal(rngs.params(), (self.lang_len + self.grid ** 3, token_dim)))
        # pos_encoding 'fourier' (ours): the grid tokens also get a learned linear map of fixed Fourier features of
        # their centres (NeRF-style, FOURIER_FREQS octaves per axis), so that attention can select a region or a
        # relative offset ("above that object") from the first step instead of learning every token's position alone
        self.fourier = (nnx.Linear(3 * 2 * FOURIER_FREQS, token_dim, use_bias=False, kernel_init=fan_in_uniform,
                                   rngs=rngs) if pos_encoding == "fourier" else None)

    def __call__(self, rgb, points, valid, proprio, lang_ids, lang_mask) -> dict:
        d0, grid = self.volume(rgb, points, valid)
        b = grid.shape[0]
        g = grid.reshape(b, -1, grid.shape[-1])  # (B, T, C_v), token order = C-order over (x, y, z)
        p = lrelu(self.proprio(proprio_features(proprio, self.time_features)))  # (B, C_v)
        x_t = jnp.concatenate([g, jnp.broadcast_to(p[:, None, :].astype(g.dtype), g.shape)], axis=-1)
        lang, lmask = self.language(lang_ids, lang_mask)
        pos = self.pos[...]
        if self.fourier is not None:
            f = self.fourier(token_fourier_features(self.grid))  # (T, C)
            pos = pos + jnp.concatenate([jnp.zeros((self.lang_len, f.shape[-1]), f.dtype), f], axis=0)
        seq = jnp.concatenate([lang.astype(x_t.dtype), x_t], axis=1) + pos.astype(x_t.dtype)
        seq_mask = jnp.concatenate([lmask.astype(bool), jnp.ones(g.shape[:2], bool)], axis=1)
        w = lmask.astype(jnp.float32)[..., None]
        pooled = jnp.sum(lang.astype(jnp.float32) * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
        return dict(d0=d0, x_t=x_t, seq=seq, seq_mask=seq_mask, lang=pooled)
