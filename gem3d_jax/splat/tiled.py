"""The tile rasteriser's XLA kernels (CPU and GPU): forward compositing and the recompute-based backward.

Inputs are the depth-sorted intersection table of ``binning`` (features as rows (F, L + PAD), every tile's
list contiguous), outputs per tile and pixel: C (3, G, P) colour without background, D (G, P) composited
depth, T (G, P) final transmittance. P = tile_size^2 pixels per tile, row-major.

Forward: per tile a ``while_loop`` over chunks of ``chunk`` list entries (``composite.fwd_chunk``), ending at
the tile's list end or once every pixel has stopped. Only (C, D, T) are kept for the backward.
Backward: recompute in the same order (``composite.bwd_chunk``) and emit one gradient row per intersection
(reduced over the tile's pixels, no atomics); ``jax.grad`` then carries these rows to the Gaussians
through the (low-contention) transpose of the gather in ``binning`` and through the projection.
The custom VJP that picks this kernel or the Pallas one (``pallas_gpu``) is ``raster.raster``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from gem3d_jax.splat import composite
from gem3d_jax.splat.types import NUM_FEATURES, RasterConfig


def _tile_xy(cfg: RasterConfig, g):
    t = lax.rem(g, cfg.tiles_per_view)
    return lax.rem(t, cfg.tiles_x), lax.div(t, cfg.tiles_x)


def _rows(block):
    return tuple(block[k] for k in range(NUM_FEATURES))


def raster_fwd(cfg: RasterConfig, feats, start, count):
    """Forward: feats (F, L + PAD) float32, start / count (G,) int32 -> C (3, G, P), D (G, P), T (G, P)."""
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


def raster_bwd(cfg: RasterConfig, feats, start, count, tile_of, cot):
    """Backward: per-intersection gradient rows (F, L + PAD) of the 6 cotangent planes ``cot`` (each (G, P)),
    zero where nothing was composited; tile_of (L,) int32 the tile of each list entry."""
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


def tiles_to_images(x, num_views: int, cfg: RasterConfig, height: int, width: int):
    """(G, P) or (G, P, c) per-tile values -> (V, H, W) or (V, H, W, c) images."""
    ts = cfg.tile_size
    tail = x.shape[2:]
    x = x.reshape((num_views, cfg.tiles_y, cfg.tiles_x, ts, ts) + tail)
    x = jnp.moveaxis(x, 3, 2)  # (V, ty, ts_row, tx, ts_col, ...)
    x = x.reshape((num_views, cfg.tiles_y * ts, cfg.tiles_x * ts) + tail)
    return x[:, :height, :width]
