"""Pallas (Triton backend) kernels for the tile rasteriser, behind ``tiled.raster``'s custom VJP.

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
numbers) is caught by ``probe`` on a tiny problem, and ``render`` then falls back to the XLA path with a
warning. The kernels also run under ``interpret=True`` on CPU, where the tests compare them with the XLA path.
"""

from __future__ import annotations

import functools
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np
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
    del zeros_ref  # aliased to out_ref: the output starts as zeros
    B, P, U = cfg.chunk, cfg.tile_size**2, cfg.unroll
    g, s, n, px, py = _tile_setup(cfg, start_ref, count_ref)
    lane = jnp.arange(B, dtype=jnp.int32)
    cot = tuple(ct_ref[k, g, :] for k in range(6))

    def cond(c):
        return (c[0] * (B * U) < n) & (jnp.min(c[2]) < 0.5)

    def body(c):
        i, st = c[0], c[1:]

        def step(j, st):
            k0 = (i * U + j) * B
            kvalid = k0 + lane < n
            grads, st = composite.bwd_chunk(_load_rows(feat_ref, s + k0, B), kvalid, px, py, st, cot)
            for k in range(NUM_FEATURES):
                plt.store(out_ref.at[jnp.int32(k), pl.ds(s + k0, B)], grads[k], mask=kvalid)
            return st

        st = lax.fori_loop(0, U, step, tuple(st))
        return (i + 1, *st)

    z = jnp.zeros((P,), jnp.float32)
    lax.while_loop(cond, body, (jnp.int32(0), z, z, z))


def raster_fwd(cfg, feats, start, count):
    """Pallas forward: same contract as ``tiled._fwd_xla``."""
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
    zeros = jnp.zeros(feats.shape, jnp.float32)
    return pl.pallas_call(
        functools.partial(_bwd_kernel, cfg=cfg),
        out_shape=jax.ShapeDtypeStruct(feats.shape, jnp.float32),
        grid=(G,),
        input_output_aliases={4: 0},
        interpret=cfg.interpret,
        compiler_params=_compiler_params(cfg),
        name="splat_raster_bwd",
    )(start, count, feats, ct, zeros)


# ---------------------------------------------------------------------------------------------------------
# Availability probe: compile and run the kernels once on a tiny problem and compare with the XLA path.

_PROBE_CACHE: dict[tuple, str | None] = {}


def _probe_problem():
    """A tiny, fixed, dense two-tile problem (one 32x16 view), built in numpy."""
    from gem3d_jax.splat.types import Gaussians

    rng = np.random.default_rng(0)
    n = 96
    means = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.15, 0.15, n), rng.uniform(-0.2, 0.2, n)], -1)
    q = rng.normal(size=(n, 4))
    g = Gaussians(
        means=jnp.asarray(means, jnp.float32),
        quats=jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), jnp.float32),
        scales=jnp.asarray(rng.uniform(0.01, 0.05, (n, 3)), jnp.float32),
        opacities=jnp.asarray(rng.uniform(0.2, 0.9, n), jnp.float32),
        colors=jnp.asarray(rng.uniform(0, 1, (n, 3)), jnp.float32),
    )
    K = np.array([[[40.0, 0, 16.0], [0, 40.0, 8.0], [0, 0, 1]]], np.float32)
    c2w = np.eye(4, dtype=np.float32)[None].copy()
    c2w[0, 2, 3] = -1.0  # camera at z = -1 looking along +z at the origin
    return g, jnp.asarray(K), jnp.asarray(c2w)


def probe(chunk: int = 4, num_warps: int = 8, tile_size: int = 16, interpret: bool = False) -> str | None:
    """Compiles and runs the kernels (forward and backward) on a tiny problem and compares them with the XLA
    path. Returns None if they work, else the reason (a string). Cached per configuration and platform."""
    key = (chunk, num_warps, tile_size, interpret, jax.default_backend())
    if key in _PROBE_CACHE:
        return _PROBE_CACHE[key]
    err = import_error()
    if err is None:
        # In a fresh thread: JAX's trace state is per thread, so the probe compiles and runs eagerly even when
        # ``render`` is being traced under the caller's jit / vmap / grad.
        box: list = []

        def work():
            try:
                box.append(_run_probe(chunk, num_warps, tile_size, interpret))
            except Exception as e:  # lowering / compile / runtime failure of the kernel
                msg = str(e).strip().splitlines()
                box.append(f"{type(e).__name__}: {msg[0][:300] if msg else ''}")

        t = threading.Thread(target=work, name="splat-pallas-probe")
        t.start()
        t.join()
        err = box[0] if box else "probe thread died"
    _PROBE_CACHE[key] = err
    return err


def _run_probe(chunk, num_warps, tile_size, interpret) -> str | None:
    from gem3d_jax.splat import api

    g, K, c2w = _probe_problem()
    from envs.cameras import Rig

    rig = Rig(K=K, cam2world=c2w)
    opts = dict(tile_capacity=128, max_intersections=None, near_plane=0.01, far_plane=1e10, eps2d=0.3,
                radius_clip=0.0, tile_size=tile_size, chunk=chunk, num_warps=num_warps, interpret=interpret)

    def loss(gs, backend):
        out = api.render_resolved(gs, rig, 16, 32, (0.1, 0.2, 0.3), backend=backend, **opts)
        w = jnp.linspace(0.5, 1.5, out.rgb.size).reshape(out.rgb.shape)
        return jnp.sum(out.rgb * w) + jnp.sum(out.depth) + jnp.sum(out.alpha), out

    (_, ok), gk = jax.jit(jax.value_and_grad(lambda x: loss(x, "pallas"), has_aux=True))(g)
    (_, ox), gx = jax.jit(jax.value_and_grad(lambda x: loss(x, "tiled"), has_aux=True))(g)
    img_err = float(np.max(np.abs(np.asarray(ok.rgb) - np.asarray(ox.rgb))))
    cover = float(np.mean(np.asarray(ox.alpha) > 0.5))
    gerr = max(
        float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / (np.linalg.norm(np.asarray(b)) + 1e-12))
        for a, b in zip(jax.tree_util.tree_leaves(gk), jax.tree_util.tree_leaves(gx))
    )
    if not (np.isfinite(img_err) and img_err < 1e-3):
        return f"kernel forward disagrees with the XLA path (max |diff| = {img_err:.3g})"
    if not (np.isfinite(gerr) and gerr < 1e-2):
        return f"kernel backward disagrees with the XLA path (relative gradient error {gerr:.3g})"
    if cover < 0.2:  # the probe scene must exercise compositing
        return f"probe scene too sparse (coverage {cover:.2f})"
    return None


def warn_fallback(reason: str) -> None:
    warnings.warn(
        f"gem3d_jax.splat: the Pallas GPU kernel is unavailable ({reason}); using the tiled XLA path instead",
        RuntimeWarning,
        stacklevel=3,
    )
