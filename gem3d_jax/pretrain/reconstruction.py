"""GEM3D's point recovery (§3.1.2; docs/PAPER.md §1.5-§1.6, §5): voxel-query seeds and Snowflake upsampling.

    F --coarse cross-attn over AdaptiveAvgPool(F, d), DCA over F, MLP--> seeds P0 (d^3)
    [SnowflakeNet's merge with the observed points]  P0 --SPD--> P1 --SPD--> P2 --SPD--> P3

Seeds and points are world metres; every module takes a leading batch axis B.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.geometry.bounds import bounds_array, flat_bounds
from gem3d_jax.nn.attention import AttentionBlock
from gem3d_jax.nn.deformable import DeformableCrossAttention3D
from gem3d_jax.nn.layers import MLP, pe_dim, positional_encoding, scaled_init
from gem3d_jax.nn.spd import SPD
from gem3d_jax.pretrain.config import ReconstructorConfig

__all__ = ["SeedGenerator", "PointDecoder", "merge_partial_input", "logit"]


def logit(u):
    """Inverse sigmoid of u in (0, 1) (numpy)."""
    return np.log(u) - np.log1p(-u)


class SeedGenerator(nnx.Module):
    """Learnable voxel queries -> coarse cross-attention -> DCA (or plain cross-attention) -> seed xyz.

    Seed frame (paper: not given): box-normalised u = sigmoid(logit(u_ref) + MLP(token)), mapped into the bounds
    (world = min + u (max - min)), with u_ref the centre of the query's coarse cell: at init every seed sits at its
    cell centre (no collapse to the box centre) and can still reach any point of the box.
    Call: F (B, D, D, D, C) -> seeds (B, d^3, 3) world metres, tokens (B, d^3, query_dim), aux.
    """

    def __init__(self, cfg: ReconstructorConfig, feat_dim: int, bounds: np.ndarray, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, qd = cfg.d, cfg.query_dim
        self.bounds = flat_bounds(bounds_array(bounds))  # float32-rounded, as the geometry sees them
        self.queries = nnx.Param(jax.random.normal(rngs.params(), (d ** 3, qd)) * 0.02)
        self.ctx_pos = nnx.Linear(pe_dim(3, 4), feat_dim, rngs=rngs)
        self.coarse = nnx.List([AttentionBlock(qd, feat_dim, cfg.coarse_heads, ffn_mult=cfg.ffn_mult, rngs=rngs)
                                for _ in range(cfg.coarse_layers)])
        if cfg.use_dca:
            self.dca = nnx.List([
                DeformableCrossAttention3D(qd, feat_dim, cfg.dca_heads, cfg.dca_points,
                                           offset_range=cfg.dca_offset_range, cpb_hidden=cfg.cpb_hidden,
                                           cpb_scale=cfg.cpb_scale, ffn_mult=cfg.ffn_mult, rngs=rngs)
                for _ in range(cfg.dca_layers)])
            self.plain = None
        else:
            self.dca = None
            self.plain = AttentionBlock(qd, feat_dim, cfg.dca_heads, ffn_mult=cfg.ffn_mult, rngs=rngs)
        self.head = MLP(qd, [qd], 3, final_kernel_init=scaled_init(0.1), rngs=rngs)

    def _bounds(self):
        return bounds_array(self.bounds)

    def reference_points(self) -> np.ndarray:
        """(d^3, 3) world centres of the coarse cells (C order over x, y, z), numpy."""
        b, d = self._bounds(), self.cfg.d
        ijk = np.stack(np.meshgrid(*[np.arange(d)] * 3, indexing="ij"), -1).reshape(-1, 3)
        return (b[0] + (ijk + 0.5) * (b[1] - b[0]) / d).astype(np.float32)

    def _pooled_tokens(self, F: jax.Array, size: int) -> jax.Array:
        b = F.shape[0]
        pooled = geo.adaptive_avg_pool3d(F, size).reshape(b, size ** 3, F.shape[-1])
        ijk = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3)
        u = ((ijk + 0.5) / size).astype(np.float32)
        return pooled + self.ctx_pos(positional_encoding(jnp.asarray(u), 4, 1.0 * math.pi))

    def __call__(self, F: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
        cfg = self.cfg
        b = F.shape[0]
        bounds = self._bounds()
        ref = self.reference_points()
        q = jnp.broadcast_to(self.queries[...].astype(F.dtype), (b, *self.queries.shape))
        ctx = self._pooled_tokens(F, cfg.d)
        for blk in self.coarse:
            q = blk(q, ctx)
        aux: dict = {}
        if self.dca is not None:
            cell = (bounds[1] - bounds[0]) / cfg.d
            for layer in self.dca:
                q, a = layer(q, jnp.asarray(ref), F, bounds, cell)
            aux["dca_sample_points"] = a["sample_points"]
        else:
            q = self.plain(q, self._pooled_tokens(F, cfg.nodca_pool or 2 * cfg.d))
        u_ref = (ref - bounds[0]) / (bounds[1] - bounds[0])
        u = jax.nn.sigmoid(jnp.asarray(logit(u_ref)) + self.head(q))
        seeds = jnp.asarray(bounds[0]) + u * jnp.asarray(bounds[1] - bounds[0])
        return seeds, q, aux


class PointDecoder(nnx.Module):
    """Seeds -> denser point sets. Snowflake (default): 3 SPD stages; else one MLP (the 'w/o Snowflake' ablation).

    Call: seeds (B, S, 3), tokens (B, S, query_dim), F (B, D, D, D, C) -> tuple of point sets, one per
    ``cfg.stage_ids`` after the seeds (each (B, n_i, 3) world metres).
    """

    def __init__(self, cfg: ReconstructorConfig, feat_dim: int, bounds: np.ndarray, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.bounds = flat_bounds(bounds_array(bounds))  # float32-rounded, as the geometry sees them
        if cfg.use_snowflake:
            self.stages = nnx.List([
                SPD(feat_dim, int(r), float(s), dim=cfg.spd_dim, n_knn=cfg.n_knn, pos_scale=cfg.knn_pos_scale,
                    rngs=rngs)
                for r, s in zip(cfg.up_factors, cfg.disp_scales)])
            self.single = None
        else:
            self.stages = None
            self.total_r = int(np.prod(cfg.up_factors))
            self.single = MLP(cfg.query_dim + feat_dim + pe_dim(3, 6), [2 * cfg.spd_dim, 2 * cfg.spd_dim],
                              3 * self.total_r, rngs=rngs)

    def __call__(self, seeds: jax.Array, tokens: jax.Array, F: jax.Array) -> tuple[jax.Array, ...]:
        bounds = bounds_array(self.bounds)
        sample = jax.vmap(lambda vol, p: geo.trilinear_sample(vol, p, bounds))
        if self.stages is not None:
            outs, pts, ctx = [], seeds, None
            for spd in self.stages:
                pts, ctx = spd(pts, sample(F, pts), ctx, bounds)
                outs.append(pts)
            return tuple(outs)
        b, s, _ = seeds.shape
        u = (seeds - bounds[0]) / (bounds[1] - bounds[0])
        x = jnp.concatenate([tokens, sample(F, seeds), positional_encoding(u)], -1)
        off = jnp.tanh(self.single(x).reshape(b, s, self.total_r, 3)) * float(sum(self.cfg.disp_scales))
        return ((seeds[:, :, None, :] + off).reshape(b, s * self.total_r, 3),)


def merge_partial_input(seeds: jax.Array, tokens: jax.Array, observed: jax.Array, observed_mask: jax.Array
                        ) -> tuple[jax.Array, jax.Array]:
    """SnowflakeNet's seed merge: FPS(generated seeds U observed points) back to S seeds.

    seeds (B, S, 3), tokens (B, S, Q), observed (B, N, 3) world metres with observed_mask (B, N).
    Returns seeds (B, S, 3) and tokens (B, S, Q); an observed point takes the token of its nearest generated seed.
    FPS starts at generated seed 0; the selection carries no gradient, the chosen generated seeds do.
    """
    S = seeds.shape[1]

    def one(s, t, p, m):
        p = jax.lax.stop_gradient(p)
        pool = jnp.concatenate([s, p], 0)
        mask = jnp.concatenate([jnp.ones((S,), bool), m], 0)
        idx, _ = geo.farthest_point_sample(jax.lax.stop_gradient(pool), mask, S)
        near = geo.nearest_index(p, s)
        return pool[idx], jnp.concatenate([t, t[near]], 0)[idx]

    return jax.vmap(one)(seeds, tokens, observed, observed_mask)
