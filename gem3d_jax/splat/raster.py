"""The tile rasteriser behind one custom VJP: routes ``RasterConfig.backend`` to the XLA kernels (``tiled``) or the
Pallas-Triton kernels (``pallas_gpu``). ``api`` decides which backend a render uses; the kernels import neither
this module nor ``api``.

Forward saves only (C, D, T); the backward recomputes the compositing in the same order (no per-pixel history is
stored) and returns one gradient row per intersection.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from gem3d_jax.splat import pallas_gpu, tiled
from gem3d_jax.splat.types import RasterConfig

__all__ = ["raster", "forward", "backward"]


def forward(cfg: RasterConfig, feats, start, count):
    """C (3, G, P), D (G, P), T (G, P) of the sorted table feats (F, L + PAD), start / count (G,) int32."""
    if cfg.backend == "pallas":
        return pallas_gpu.raster_fwd(cfg, feats, start, count)
    return tiled.raster_fwd(cfg, feats, start, count)


def backward(cfg: RasterConfig, feats, start, count, tile_of, cot):
    """Per-intersection gradient rows (F, L + PAD) of the cotangent planes ``cot`` (6 arrays (G, P))."""
    if cfg.backend == "pallas":
        return pallas_gpu.raster_bwd(cfg, feats, start, count, cot)
    return tiled.raster_bwd(cfg, feats, start, count, tile_of, cot)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def raster(cfg: RasterConfig, feats, start, count, tile_of):
    """Composites every tile's list. feats (F, L + PAD) float32, start/count (G,) int32, tile_of (L,) int32.
    Returns C (3, G, P), D (G, P), T (G, P) float32."""
    return forward(cfg, feats, start, count)


def _raster_fwd(cfg, feats, start, count, tile_of):
    C, D, T = forward(cfg, feats, start, count)
    return (C, D, T), (feats, start, count, tile_of, C, D, T)


def _raster_bwd(cfg, res, cts):
    feats, start, count, tile_of, C, D, T = res
    vC, vD, vT = cts
    G_tot = jnp.sum(C * vC, axis=0) + D * vD
    cot = (vC[0], vC[1], vC[2], vD, G_tot, T * vT)
    dfeats = backward(cfg, feats, start, count, tile_of, cot)
    return dfeats, None, None, None


raster.defvjp(_raster_fwd, _raster_bwd)
