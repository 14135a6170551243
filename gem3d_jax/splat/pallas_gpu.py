"""Pallas (Triton backend) kernels for the tile rasteriser, behind ``raster.raster``'s custom VJP.

One program per 16x16 tile (grid = (G,)), its 256 pixels as one vector (8 warps: one pixel per thread, as in
gsplat). The program walks its tile's contiguous slice of the sorted intersection table in chunks of B
entries (a dynamic-trip-count ``while_loop`` that ends at the list end or once every pixel has stopped; the
stop test, a cross-warp reduction, runs once per ``unroll`` chunks) and applies exactly the chunk maths of the
XLA path (``composite.fwd_chunk`` / ``bwd_chunk``), so both paths give the same numbers up to rounding.
B is small (4) because every (B, 256) intermediate lives in registers: with Triton 3.6 for sm_90a, B = 4 gives
48 registers per thread forward and ~100 backward (no spills), B = 16 gives 254 and spills in the backward.

The backward writes one gradient row per intersection with masked stores (each intersection belongs to one
tile: no atomics, deterministic) into a zero-initialised buffer (``input_output_aliases``).

Why Triton: it is the Pallas GPU backend that lowers data-dependent scalar loads, dynamic-length loops and
``cumsum`` (``tt.scan``) directly; it is deprecated from jax 0.11 in favour of Mosaic GPU but still shipped,
and Mosaic GPU has no cumsum yet. Every failure (no Pallas, no Triton, lowering or compile errors, wrong
numbers) is caught by ``api.probe_pallas`` on a tiny problem, and ``render`` then falls back to the XLA path with a
warning. The kernels also run under ``interpret=True`` on CPU, where the tests compare them with the XLA path.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from gem3d_jax.splat import composite
from gem3d_jax.splat.types import NUM_FEATURES

try:  # feature detection: every piece the kernels need
    from jax.experimental import pallas as pl

    _PALLAS_ERROR = None
except Exception as e:  # pragma: no cover - depends on the installed jax
    pl = None
    _PALLAS_ERROR = f"jax.experimental.pallas unavailable: {e!r}"

try:
    from jax.experimental.pallas import triton as plt

    _TRITON_ERROR = None
except Exception as e:  # pragma: no cover - depends on the installed jax
    plt = None
    _TRITON_ERROR = f"jax.experimental.pallas.triton unavailable: {e!r}"


def import_error() -> str | None:
    """Why the Pallas Triton kernels cannot even be built here (None if the modules import)."""
    return _PALLAS_ERROR or _TRITON_ERROR


def _compiler_params(cfg):
    if cfg.interpret:
        return None
    return plt.CompilerParams(num_warps=cfg.num_warps, num_stages=1)


def _tile_setup(cfg, start_ref, count_ref):
    g = pl.program_id(0)
    s = start_ref[g]
    n = count_ref[g]
    t = lax.rem(g, cfg.tiles_per_view)
    px, py = composite.pixel_centres(lax.rem(t, cfg.tiles_x), lax.div(t, cfg.tiles_x), cfg.tile_size)
    return g, s, n, px, py


def _load_rows(feat_ref, off, B):
    return tuple(feat_ref[k, pl.ds(off, B)] for k in range(NUM_FEATURES))


def _fwd_kernel(start_ref, count_ref, feat_ref, c_ref, d_ref, t_ref, *, cfg):
    B, P, U = cfg.chunk, cfg.tile_size**2, cfg.unroll
    g, s, n, px, py = _tile_setup(cfg, start_ref, count_ref)
    lane = jnp.arange(B, dtype=jnp.int32)

    def cond(c):  # the cross-warp "any pixel still alive" test runs once per U chunks
        return (c[0] * (B * U) < n) & (jnp.min(c[2]) < 0.5)

    def body(c):
        i, st = c[0], c[1:]

        def step(j, st):
            k0 = (i * U + j) * B
            return composite.fwd_chunk(_load_rows(feat_ref, s + k0, B), k0 + lane < n, px, py, st)

        st = lax.fori_loop(0, U, step, st)
        return (i + 1, *st)

    z = jnp.zeros((P,), jnp.float32)
    _, logT, _, Cr, Cg, Cb, D = lax.while_loop(cond, body, (jnp.int32(0), z, z, z, z, z, z))
    c_ref[0, g, :] = Cr
    c_ref[1, g, :] = Cg
    c_ref[2, g, :] = Cb
    d_ref[g, :] = D
    t_ref[g, :] = jnp.exp(logT)


def _bwd_kernel(start_ref, count_ref, feat_ref, ct_ref, zeros_ref, out_ref, *, cfg):
    """Per-intersection gradient rows into out (F, L + PAD). With ``cfg.bwd_groups`` W > 1 (the kernel-v2
    experiment) the tile's pixels are (W, P / W) arrays: each gradient field is summed over each group only (inside
    a warp when a group is one warp's 32 pixels) and written as (B, W) partial rows into out (F, L + PAD, W), which
    ``raster_bwd`` sums over the groups."""
    del zeros_ref  # aliased to out_ref: the output starts as zeros
    B, P, U, W = cfg.chunk, cfg.tile_size**2, cfg.unroll, cfg.bwd_groups
    g, s, n, px, py = _tile_setup(cfg, start_ref, count_ref)
    if W > 1:
        t = lax.rem(g, cfg.tiles_per_view)
        px, py = composite.pixel_centres_grouped(lax.rem(t, cfg.tiles_x), lax.div(t, cfg.tiles_x), cfg.tile_size, W)
        cot = tuple(ct_ref[k, g, :, :] for k in range(6))
    else:
        cot = tuple(ct_ref[k, g, :] for k in range(6))
    lane = jnp.arange(B, dtype=jnp.int32)

    def cond(c):
        return (c[0] * (B * U) < n) & (jnp.min(c[2]) < 0.5)

    def body(c):
        i, st = c[0], c[1:]

        def step(j, st):
            k0 = (i * U + j) * B
            kvalid = k0 + lane < n
            grads, st = composite.bwd_chunk(_load_rows(feat_ref, s + k0, B), kvalid, px, py, st, cot)
            for k in range(NUM_FEATURES):
                if W > 1:
                    plt.store(out_ref.at[jnp.int32(k), pl.ds(s + k0, B), :], grads[k],
                              mask=jnp.broadcast_to(kvalid[:, None], (B, W)))
                else:
                    plt.store(out_ref.at[jnp.int32(k), pl.ds(s + k0, B)], grads[k], mask=kvalid)
            return st

        st = lax.fori_loop(0, U, step, tuple(st))
        return (i + 1, *st)

    z = jnp.zeros(px.shape, jnp.float32)
    lax.while_loop(cond, body, (jnp.int32(0), z, z, z))


def raster_fwd(cfg, feats, start, count):
    """Pallas forward: same contract as ``tiled.raster_fwd``."""
    G, P = start.shape[0], cfg.tile_size**2
    out_shape = (
        jax.ShapeDtypeStruct((3, G, P), jnp.float32),
        jax.ShapeDtypeStruct((G, P), jnp.float32),
        jax.ShapeDtypeStruct((G, P), jnp.float32),
    )
    return pl.pallas_call(
        functools.partial(_fwd_kernel, cfg=cfg),
        out_shape=out_shape,
        grid=(G,),
        interpret=cfg.interpret,
        compiler_params=_compiler_params(cfg),
        name="splat_raster_fwd",
    )(start, count, feats)


def raster_bwd(cfg, feats, start, count, cot):
    """Pallas backward: per-intersection gradient rows (F, L + PAD), zero where nothing was composited."""
    G = start.shape[0]
    ct = jnp.stack(cot)  # (6, G, P)
    W = cfg.bwd_groups
    if W > 1:  # RasterConfig checked W (a power of two dividing the tile's pixels)
        ct = ct.reshape(6, G, W, cfg.tile_size**2 // W)
    zeros = jnp.zeros(feats.shape + ((W,) if W > 1 else ()), jnp.float32)
    out = pl.pallas_call(
        functools.partial(_bwd_kernel, cfg=cfg),
        out_shape=jax.ShapeDtypeStruct(zeros.shape, jnp.float32),
        grid=(G,),
        input_output_aliases={4: 0},
        interpret=cfg.interpret,
        compiler_params=_compiler_params(cfg),
        name="splat_raster_bwd" if W == 1 else "splat_raster_bwd_grouped",
    )(start, count, feats, ct, zeros)
    return jnp.sum(out, axis=-1) if W > 1 else out
