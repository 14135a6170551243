"""3D deformable cross-attention (DCA) with a continuous, log-spaced positional bias (paper Alg. 2).

For every query q (with a reference position p0, the centre of its voxel in the coarse d^3 grid) and every
head h, an offset predictor gives K offsets; the dense volume F is sampled trilinearly at p0 + dp_hk, the
samples are projected to keys and values of that head, and

    logits_hk = <q_h, k_hk> / sqrt(head_dim) + CPB(dp_hk)_h,   A = softmax_k(logits),   out_h = (1/K) sum_k A_k v_hk

(the extra 1/K after the softmax is the paper's, docs/PAPER.md §1.5; it only rescales). Heads are concatenated, an
output projection, a residual and a pre-norm FFN follow. Dot-product logits over sampled keys follow DAT
(LeapLabTHU/DAT), not Deformable-DETR/VoxFormer's query-predicted weights (docs/PAPER.md §6.2).

Choices where the paper is silent (also in the README table):
- offsets are ``tanh(raw) * offset_range`` in units of the *coarse cell* (the query's voxel, edge (max-min)/d),
  so every query looks within ``offset_range`` cells of its own cell centre; default range 1.0.
- offset init (VoxFormer/DAT style, no data dependence at init): weights 0, biases spread the K points of each
  head on fixed directions (a golden-angle spiral, different per head) at radii (k+1)/K * 0.5 of the range.
- CPB: the displacement in coarse cells times ``cpb_scale`` (4.0, DAT's factor), log-spaced as
  sign(x) log2(|x|+1) / log2(8), then MLP(3 -> 32 -> heads, ReLU, no final bias) (DAT's log-CPB for 3D).
- sampled features are layer-normalised before the key/value projections (F has no fixed scale).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.nn.layers import MLP

__all__ = ["log_spaced", "ContinuousPositionBias", "DeformableCrossAttention3D", "spiral_directions"]


def log_spaced(x: jax.Array) -> jax.Array:
    """sign(x) * log2(|x| + 1) / log2(8), elementwise (Swin-V2 / DAT log-spacing)."""
    return jnp.sign(x) * jnp.log2(jnp.abs(x) + 1.0) / math.log2(8.0)


def spiral_directions(n: int) -> np.ndarray:
    """(n, 3) float32 unit vectors spread over the sphere (golden-angle spiral), deterministic."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1).astype(np.float32)


class ContinuousPositionBias(nnx.Module):
    """log-CPB: rel (..., 3) displacement (coarse-cell units) -> (..., num_heads) additive logit bias."""

    def __init__(self, num_heads: int, hidden: int = 32, scale: float = 4.0, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(3, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, num_heads, use_bias=False, rngs=rngs)
        self.scale = scale

    def __call__(self, rel: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.relu(self.fc1(log_spaced(rel * self.scale))))


class DeformableCrossAttention3D(nnx.Module):
    """One DCA layer: queries (B, Q, dim) attend to K trilinear samples of F per head around their references.

    Args (constructor):
      dim: query width. value_dim: channels C of the volume F. num_heads, num_points (K per head).
      offset_range: max |offset| per axis in coarse cells. cpb_hidden / cpb_scale: see the module docstring.
      ffn_mult: hidden width of the FFN as a multiple of dim.
    Call:
      q: (B, Q, dim); ref: (Q, 3) or (B, Q, 3) world metres (reference centres); volume: (B, D, D, D, C);
      bounds: (2, 3) world box of the volume; cell: (3,) coarse cell edge in metres.
    Returns (B, Q, dim) and an aux dict: 'sample_points' (B, Q, H, K, 3) world, 'attn' (B, Q, H, K) (already
    divided by K), 'heads' (B, Q, H, head_dim) the attention output before the output projection.
    """

    def __init__(
        self,
        dim: int,
        value_dim: int,
        num_heads: int = 8,
        num_points: int = 8,
        *,
        offset_range: float = 1.0,
        cpb_hidden: int = 32,
        cpb_scale: float = 4.0,
        ffn_mult: int = 2,
        rngs: nnx.Rngs,
    ):
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.dim, self.num_heads, self.num_points = dim, num_heads, num_points
        self.head_dim = dim // num_heads
        self.offset_range = float(offset_range)
        h, k = num_heads, num_points
        dirs = spiral_directions(h * k).reshape(h, k, 3)
        radii = ((np.arange(k) + 1.0) / k * 0.5).astype(np.float32)
        init_bias = np.arctanh(np.clip(dirs * radii[None, :, None], -0.95, 0.95)).reshape(-1)

        self.norm_q = nnx.LayerNorm(dim, rngs=rngs)
        self.offsets = nnx.Linear(
            dim, h * k * 3, kernel_init=nnx.initializers.zeros_init(),
            bias_init=lambda *_: jnp.asarray(init_bias), rngs=rngs,
        )
        self.to_q = nnx.Linear(dim, dim, use_bias=False, rngs=rngs)
        self.norm_kv = nnx.LayerNorm(value_dim, rngs=rngs)
        self.to_kv = nnx.Linear(value_dim, 2 * dim, use_bias=False, rngs=rngs)  # [keys | values]
        self.cpb = ContinuousPositionBias(h, cpb_hidden, cpb_scale, rngs=rngs)
        self.to_out = nnx.Linear(dim, dim, rngs=rngs)
        self.norm_ff = nnx.LayerNorm(dim, rngs=rngs)
        self.ffn = MLP(dim, [ffn_mult * dim], dim, act="gelu", rngs=rngs)

    def __call__(self, q: jax.Array, ref: jax.Array, volume: jax.Array, bounds, cell) -> tuple[jax.Array, dict]:
        b, nq, _ = q.shape
        h, k, dh = self.num_heads, self.num_points, self.head_dim
        bounds = jnp.asarray(bounds, q.dtype)
        cell = jnp.asarray(cell, q.dtype)
        ref = jnp.broadcast_to(ref, (b, nq, 3))

        qn = self.norm_q(q)
        rel = jnp.tanh(self.offsets(qn).reshape(b, nq, h, k, 3)) * self.offset_range  # coarse cells
        pts = ref[:, :, None, None, :] + rel * cell  # (B, Q, H, K, 3) world
        samp = jax.vmap(lambda vol, p: geo.trilinear_sample(vol, p.reshape(-1, 3), bounds))(volume, pts)
        samp = self.norm_kv(samp.reshape(b, nq, h, k, -1))  # (B, Q, H, K, C)

        # Per-head projection of that head's own samples: the (C, 2 dim) kernel viewed as (C, 2, H, dh).
        wkv = self.to_kv.kernel[...].reshape(-1, 2, h, dh)
        kv = jnp.einsum("bqhkc,cihd->ibqhkd", samp, wkv)
        keys, vals = kv[0], kv[1]
        qh = self.to_q(qn).reshape(b, nq, h, dh)

        logits = jnp.einsum("bqhd,bqhkd->bqhk", qh, keys) / math.sqrt(dh)
        bias_all = self.cpb(rel)  # (B, Q, H, K, H): the bias of sample (h, k) for every head
        logits = logits + jnp.einsum("bqhkg,hg->bqhk", bias_all, jnp.eye(h, dtype=q.dtype))
        attn = jax.nn.softmax(logits, axis=-1) / k  # the paper's extra 1/N_p
        heads = jnp.einsum("bqhk,bqhkd->bqhd", attn, vals)
        x = q + self.to_out(heads.reshape(b, nq, h * dh))
        x = x + self.ffn(self.norm_ff(x))
        return x, {"sample_points": pts, "attn": attn, "heads": heads}
