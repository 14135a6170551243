"""Tile rasteriser with a custom VJP: the XLA implementation (CPU and GPU) and the dispatch to the Pallas
kernel (``pallas_gpu``), which sits behind the same ``custom_vjp``.

Inputs are the depth-sorted intersection table of ``binning`` (features as rows (F, L + PAD), every tile's
list contiguous), outputs per tile and pixel: C (3, G, P) colour without background, D (G, P) composited
depth, T (G, P) final transmittance. P = tile_size^2 pixels per tile, row-major.

Forward: per tile a ``while_loop`` over chunks of ``chunk`` list entries (``composite.fwd_chunk``), ending at
the tile's list end or once every pixel has stopped. Only (C, D, T) are kept for the backward.
Backward: recompute in the same order (``composite.bwd_chunk``) and emit one gradient row per intersection
(reduced over the tile's pixels, no atomics); ``jax.grad`` then carries these rows to the Gaussians
through the (low-contention) transpose of the gather in ``binning`` and through the projection.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from gem3d_jax.splat import composite
from gem3d_jax.splat.types import NUM_FEATURES


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """Static configuration of one rasteriser call (hashable; a ``custom_vjp`` non-differentiable argument)."""

    tiles_x: int
    tiles_y: int
    tile_size: int
    capacity: int  # per-tile list capacity (lists are already truncated to it)
    chunk: int  # list entries per compositing step (power of two for the Pallas kernel)
    backend: str  # "xla" or "pallas"
    interpret: bool = False  # run the Pallas kernel in interpret mode (CPU tests)
    num_warps: int = 8
    unroll: int = 4  # Pallas kernel: chunks per "every pixel stopped?" test

    @property
    def tiles_per_view(self) -> int:
        return self.tiles_x * self.tiles_y


def _tile_xy(cfg: RasterConfig, g):
    t = lax.rem(g, cfg.tiles_per_view)
    return lax.rem(t, cfg.tiles_x), lax.div(t, cfg.tiles_x)


def _rows(block):
    return tuple(block[k] for k in range(NUM_FEATURES))


def _fwd_xla(cfg: RasterConfig, feats, start, count):
    B, P = cfg.chunk, cfg.tile_size**2
    G = start.shape[0]
    lane = jnp.arange(B, dtype=jnp.int32)

    def tile(s, n, g):
        px, py = composite.pixel_centres(*_tile_xy(cfg, g), cfg.tile_size)
        z = jnp.zeros((P,), jnp.float32)

        def cond(c):
            return (c[0] * B < n) & (jnp.min(c[2]) < 0.5)

        def body(c):
            i, st = c[0], c[1:]
            blk = lax.dynamic_slice_in_dim(feats, s + i * B, B, axis=1)
            st = composite.fwd_chunk(_rows(blk), i * B + lane < n, px, py, st)
            return (i + 1, *st)

        _, logT, _, Cr, Cg, Cb, D = lax.while_loop(cond, body, (jnp.int32(0), z, z, z, z, z, z))
        return jnp.stack([Cr, Cg, Cb]), D, jnp.exp(logT)

    C, D, T = jax.vmap(tile)(start, count, jnp.arange(G, dtype=jnp.int32))
    return jnp.swapaxes(C, 0, 1), D, T


def _bwd_xla(cfg: RasterConfig, feats, start, count, tile_of, cot):
    B, P = cfg.chunk, cfg.tile_size**2
    G = start.shape[0]
    capp = -(-cfg.capacity // B) * B
    lane = jnp.arange(B, dtype=jnp.int32)

    def tile(s, n, g, *ct):
        px, py = composite.pixel_centres(*_tile_xy(cfg, g), cfg.tile_size)
        z = jnp.zeros((P,), jnp.float32)

        def cond(c):
            return (c[0] * B < n) & (jnp.min(c[2]) < 0.5)

        def body(c):
            i, logT, done, cumg, buf = c
            blk = lax.dynamic_slice_in_dim(feats, s + i * B, B, axis=1)
            grads, (logT, done, cumg) = composite.bwd_chunk(
                _rows(blk), i * B + lane < n, px, py, (logT, done, cumg), ct
            )
            buf = lax.dynamic_update_slice_in_dim(buf, jnp.stack(grads), i * B, axis=1)
            return i + 1, logT, done, cumg, buf

        buf0 = jnp.zeros((NUM_FEATURES, capp), jnp.float32)
        return lax.while_loop(cond, body, (jnp.int32(0), z, z, z, buf0))[-1]

    bufs = jax.vmap(tile)(start, count, jnp.arange(G, dtype=jnp.int32), *cot)  # (G, F, capp)
    L = tile_of.shape[0]
    gc = jnp.clip(tile_of, 0, G - 1)
    k = jnp.arange(L, dtype=jnp.int32) - start[gc]
    ok = (tile_of < G) & (k >= 0) & (k < count[gc])
    d = bufs[gc, :, jnp.clip(k, 0, capp - 1)]  # (L, F)
    d = jnp.where(ok[:, None], d, 0.0).T
    return jnp.pad(d, ((0, 0), (0, feats.shape[1] - L)))


def _fwd_impl(cfg, feats, start, count):
    if cfg.backend == "pallas":
        from gem3d_jax.splat import pallas_gpu

        return pallas_gpu.raster_fwd(cfg, feats, start, count)
    return _fwd_xla(cfg, feats, start, count)


def _bwd_impl(cfg, feats, start, count, tile_of, cot):
    if cfg.backend == "pallas":
        from gem3d_jax.splat import pallas_gpu

        return pallas_gpu.raster_bwd(cfg, feats, start, count, cot)
    return _bwd_xla(cfg, feats, start, count, tile_of, cot)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def raster(cfg: RasterConfig, feats, start, count, tile_of):
    """Composites every tile's list. feats (F, L + PAD) float32, start/count (G,) int32, tile_of (L,) int32.
    Returns C (3, G, P), D (G, P), T (G, P) float32."""
    return _fwd_impl(cfg, feats, start, count)


def _raster_fwd(cfg, feats, start, count, tile_of):
    C, D, T = _fwd_impl(cfg, feats, start, count)
    return (C, D, T), (feats, start, count, tile_of, C, D, T)


def _raster_bwd(cfg, res, cts):
    feats, start, count, tile_of, C, D, T = res
    vC, vD, vT = cts
    G_tot = jnp.sum(C * vC, axis=0) + D * vD
    cot = (vC[0], vC[1], vC[2], vD, G_tot, T * vT)
    dfeats = _bwd_impl(cfg, feats, start, count, tile_of, cot)
    return dfeats, None, None, None


raster.defvjp(_raster_fwd, _raster_bwd)


def tiles_to_images(x, num_views: int, cfg: RasterConfig, height: int, width: int):
    """(G, P) or (G, P, c) per-tile values -> (V, H, W) or (V, H, W, c) images."""
    ts = cfg.tile_size
    tail = x.shape[2:]
    x = x.reshape((num_views, cfg.tiles_y, cfg.tiles_x, ts, ts) + tail)
    x = jnp.moveaxis(x, 3, 2)  # (V, ty, ts_row, tx, ts_col, ...)
    x = x.reshape((num_views, cfg.tiles_y * ts, cfg.tiles_x * ts) + tail)
    return x[:, :height, :width]
