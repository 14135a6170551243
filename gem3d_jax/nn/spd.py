"""SnowflakeNet's snowflake point deconvolution (SPD) with its skip-transformer (docs/PAPER.md §5.1), adapted to GEM3D.

Adaptation (paper §3.1.2; details ours): the global shape feature of SnowflakeNet is replaced by the per-point
trilinear sample of the dense volume F at the parents; the context feature K_curr of one stage is the next
stage's K_prev (the paper's F^c). Displacements are bounded: ``tanh(raw) * scale`` per stage, in metres.
All point-wise convolutions of the original (Conv1d k=1) are Linear layers here; BatchNorm in the position and
attention MLPs is dropped (no running statistics at batch 1; fewer ops). kNN includes the point itself.

Shapes: parents (B, N, 3) world metres, parent features (B, N, Cf), K_prev (B, N, Ck) or None.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.nn.layers import MLP, MLPRes

__all__ = ["SkipTransformer", "SPD", "knn_indices"]


def knn_indices(pos: jax.Array, k: int) -> jax.Array:
    """pos (B, N, 3) -> (B, N, k) int32 indices of each point's k nearest points (itself included).

    Uses ``gem3d_jax.geometry.knn`` per scene; indices are integer (no gradient flows through the choice)."""
    n = pos.shape[1]
    if k > n:
        raise ValueError(f"knn k ({k}) exceeds the number of points ({n})")

    def one(p):
        res = geo.knn(p, p, k, jnp.ones((n,), bool))
        if isinstance(res, (tuple, list)):
            res = next(r for r in res if jnp.issubdtype(r.dtype, jnp.integer))
        return res.astype(jnp.int32)

    return jax.vmap(one)(jax.lax.stop_gradient(pos))


def _gather(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x (B, N, C), idx (B, M, k) -> (B, M, k, C)."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)


class SkipTransformer(nnx.Module):
    """SnowflakeNet's skip-transformer: kNN vector attention from the current query features to the previous
    stage's context (key), with relative-position embeddings.

    value = MLP_Res([key, query]); q, k, v = Linear(->dim); per neighbour j of point i:
    a_ij = softmax_j(MLP(q_i - k_j + pe(p_i - p_j))) (per channel); y_i = Linear(sum_j a_ij (v_j + pe_ij)) + value_i.
    pos: (B, N, 3) (normalised units), key/query: (B, N, in_dim) -> (B, N, in_dim).
    """

    def __init__(self, in_dim: int, dim: int = 64, n_knn: int = 16, pos_hidden: int = 64, attn_mult: int = 4,
                 *, rngs: nnx.Rngs):
        self.n_knn = n_knn
        self.mlp_v = MLPRes(2 * in_dim, in_dim, in_dim, rngs=rngs)
        self.conv_key = nnx.Linear(in_dim, dim, rngs=rngs)
        self.conv_query = nnx.Linear(in_dim, dim, rngs=rngs)
        self.conv_value = nnx.Linear(in_dim, dim, rngs=rngs)
        self.pos_fc1 = nnx.Linear(3, pos_hidden, rngs=rngs)
        self.pos_fc2 = nnx.Linear(pos_hidden, dim, rngs=rngs)
        self.attn_fc1 = nnx.Linear(dim, dim * attn_mult, rngs=rngs)
        self.attn_fc2 = nnx.Linear(dim * attn_mult, dim, rngs=rngs)
        self.conv_end = nnx.Linear(dim, in_dim, rngs=rngs)

    def __call__(self, pos: jax.Array, key: jax.Array, query: jax.Array, idx: jax.Array | None = None) -> jax.Array:
        if idx is None:
            idx = knn_indices(pos, min(self.n_knn, pos.shape[1]))
        value = self.mlp_v(jnp.concatenate([key, query], -1))
        identity = value
        k = self.conv_key(key)
        q = self.conv_query(query)
        v = self.conv_value(value)
        dim = k.shape[-1]
        nb = _gather(jnp.concatenate([pos, k, v], -1), idx)  # one gather for (B, N, k, 3 + 2 dim)
        rel = pos[:, :, None, :] - nb[..., :3]
        pe = self.pos_fc2(jax.nn.relu(self.pos_fc1(rel)))
        a = q[:, :, None, :] - nb[..., 3:3 + dim] + pe
        a = self.attn_fc2(jax.nn.relu(self.attn_fc1(a)))
        a = jax.nn.softmax(a, axis=2)  # over the neighbours, per channel
        agg = jnp.sum(a * (nb[..., 3 + dim:] + pe), axis=2)
        return self.conv_end(agg) + identity


class SPD(nnx.Module):
    """One snowflake point deconvolution stage: N parents -> r * N children and the new context feature.

    Args:
      feat_dim: channels Cf of the per-parent volume feature (128 = F's width).
      up_factor: r, children per parent.
      disp_scale: bound of each displacement component, metres (children = parent + tanh(raw) * disp_scale).
      dim: internal width (SnowflakeNet 128); ctx_dim = dim.
      n_knn: neighbours of the skip-transformer (SnowflakeNet 16).
      pos_scale: the skip-transformer sees positions in box-normalised units times this factor.
    Call: parents (B, N, 3) world, parent_feat (B, N, Cf), k_prev (B, N, dim) or None, bounds (2, 3)
      -> children (B, r N, 3) world, k_curr (B, r N, dim). Child c of parent n is row n * r + c.
    """

    def __init__(self, feat_dim: int, up_factor: int, disp_scale: float, *, dim: int = 128, n_knn: int = 16,
                 pos_scale: float = 10.0, rngs: nnx.Rngs):
        if up_factor < 1:
            raise ValueError(f"up_factor must be >= 1, got {up_factor}")
        self.up_factor, self.disp_scale, self.dim, self.pos_scale = int(up_factor), float(disp_scale), dim, pos_scale
        self.mlp_1 = MLP(3, [dim // 2], dim, rngs=rngs)
        self.mlp_2 = MLP(2 * dim + feat_dim, [2 * dim], dim, rngs=rngs)
        self.skip_transformer = SkipTransformer(dim, dim=max(8, dim // 2), n_knn=n_knn, pos_hidden=max(8, dim // 2),
                                                rngs=rngs)
        self.mlp_ps = MLP(dim, [dim // 2], max(4, dim // 4), rngs=rngs)
        # SnowflakeNet's ConvTranspose1d(kernel = stride = r, no bias) == a Linear to r * dim, reshaped.
        self.ps = nnx.Linear(max(4, dim // 4), self.up_factor * dim, use_bias=False, rngs=rngs)
        self.mlp_delta_feature = MLPRes(2 * dim, dim, dim, rngs=rngs)
        self.mlp_delta = MLP(dim, [dim // 2], 3, rngs=rngs)

    def __call__(self, parents: jax.Array, parent_feat: jax.Array, k_prev: jax.Array | None, bounds
                 ) -> tuple[jax.Array, jax.Array]:
        b, n, _ = parents.shape
        r = self.up_factor
        bounds = jnp.asarray(bounds, parents.dtype)
        u = (parents - bounds[0]) / (bounds[1] - bounds[0])  # box-normalised [0, 1]^3
        f1 = self.mlp_1(u)
        pooled = jnp.broadcast_to(jnp.max(f1, axis=1, keepdims=True), f1.shape)
        q = self.mlp_2(jnp.concatenate([f1, pooled, parent_feat], -1))
        h = self.skip_transformer(u * self.pos_scale, q if k_prev is None else k_prev, q)
        child = self.ps(self.mlp_ps(h)).reshape(b, n, r, self.dim)
        h_up = jnp.broadcast_to(h[:, :, None, :], child.shape)
        k_curr = self.mlp_delta_feature(jnp.concatenate([child, h_up], -1))  # (B, N, r, dim)
        delta = jnp.tanh(self.mlp_delta(jax.nn.relu(k_curr))) * self.disp_scale
        children = parents[:, :, None, :] + delta
        return children.reshape(b, n * r, 3), k_curr.reshape(b, n * r, self.dim)
