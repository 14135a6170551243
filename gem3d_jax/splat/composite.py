"""Front-to-back compositing of one chunk of a depth-sorted tile list: the maths shared by the XLA tiled
rasteriser and the Pallas kernel (written with jnp ops that both XLA and Pallas-Triton lower; every array is
(B,), (P,) or (B, P) with B and P powers of two, as Triton needs).

Per pixel p and Gaussian i of the list (front to back), as in gsplat / INRIA:
  power = 0.5 (a dx^2 + c dy^2) + b dx dy with (dx, dy) = mean - pixel centre;
  alpha = min(0.99, o exp(-power)); the pair is skipped (alpha := 0) if power < 0 or alpha < 1/255;
  compositing stops at the first Gaussian whose inclusion would bring T to <= 1e-4 (it is excluded).
Within a chunk T is carried in log space: log T_incl = log T + cumsum(log1p(-alpha)) (paper: gsplat runs a
sequential product; the cumsum is the vectorised equivalent, equal to ~1e-6 relative), and "alive" = not yet
stopped is the prefix where log T_incl > log 1e-4.

Backward (recompute-based, no atomics): with w_i = alpha_i T_i, g_i = w_i (c_i . vC + z_i vD),
G = C . vC + D . vD (the forward's outputs dotted with their cotangents) and T_N the final transmittance,
  dL/dalpha_i = T_i (c_i . vC + z_i vD) - (G - sum_{j<=i} g_j + vT T_N) / (1 - alpha_i),
then through the clamp (no gradient where o exp(-power) > 0.99) to power, opacity, conic and mean; the
per-pair gradients are summed over the pixels of the tile, giving one gradient row per intersection.
"""

from __future__ import annotations

import jax.numpy as jnp

from gem3d_jax.splat.types import ALPHA_THRESHOLD, LOG_T_THRESHOLD, MAX_ALPHA


def _centres(p, tile_x, tile_y, tile_size: int):
    """x and y pixel-centre coordinates of the in-tile pixel indices ``p`` (row-major inside the tile)."""
    px = (tile_x * tile_size + p % tile_size).astype(jnp.float32) + 0.5
    py = (tile_y * tile_size + p // tile_size).astype(jnp.float32) + 0.5
    return px, py


def pixel_centres(tile_x, tile_y, tile_size: int):
    """(P,) x and y pixel-centre coordinates of a tile (P = tile_size^2, row-major inside the tile)."""
    return _centres(jnp.arange(tile_size * tile_size, dtype=jnp.int32), tile_x, tile_y, tile_size)


def pixel_centres_grouped(tile_x, tile_y, tile_size: int, groups: int):
    """``pixel_centres`` as (groups, P // groups) arrays (row g holds pixels g * P/groups ...), built without a
    reshape (which the Pallas-Triton lowering may route through shared memory)."""
    n = tile_size * tile_size // groups
    p = jnp.arange(groups, dtype=jnp.int32)[:, None] * n + jnp.arange(n, dtype=jnp.int32)[None, :]
    return _centres(p, tile_x, tile_y, tile_size)


def _b(v, pix):
    """A per-entry (B,) array broadcast against per-pair arrays (B, *pix.shape)."""
    return v[:, None] if pix.ndim == 1 else v[:, None, None]


def _p(v):
    """A per-pixel array (P,) or (groups, P / groups) broadcast against per-pair arrays."""
    return v[None]


def _alpha(f, kvalid, px, py):
    """Per-pair quantities of a chunk. f: 10 arrays (B,); kvalid: (B,) bool; px, py: (P,) (or (groups, P / groups):
    every per-pair array is then (B, groups, P / groups))."""
    mx, my, ca, cb, cc, op = f[0], f[1], f[2], f[3], f[4], f[5]
    dx = _b(mx, px) - _p(px)
    dy = _b(my, px) - _p(py)
    power = 0.5 * (_b(ca, px) * dx * dx + _b(cc, px) * dy * dy) + _b(cb, px) * dx * dy
    e = jnp.exp(-power)
    raw = _b(op, px) * e
    alpha = jnp.minimum(MAX_ALPHA, raw)
    ok = _b(kvalid, px) & (power >= 0.0) & (alpha >= ALPHA_THRESHOLD)
    alpha = jnp.where(ok, alpha, 0.0)
    return dx, dy, e, raw, alpha, ok


def _transmittance(alpha, logT, done):
    """log T bookkeeping of a chunk. Returns (alive (B,P) bool, T_excl (B,P), new logT, new done)."""
    l = jnp.log1p(-alpha)
    logT_incl = logT[None] + jnp.cumsum(l, axis=0)
    alive = (logT_incl > LOG_T_THRESHOLD) & (done[None] < 0.5)
    T_excl = jnp.exp(logT_incl - l)
    new_logT = logT + jnp.sum(jnp.where(alive, l, 0.0), axis=0)
    n_alive = jnp.sum(alive.astype(jnp.int32), axis=0)
    new_done = jnp.where(n_alive < alive.shape[0], 1.0, done)
    return alive, T_excl, new_logT, new_done


def fwd_chunk(f, kvalid, px, py, state):
    """One chunk of the forward. state = (logT, done, Cr, Cg, Cb, D), each (P,) float32; returns the new state."""
    logT, done, Cr, Cg, Cb, D = state
    _, _, _, _, alpha, _ = _alpha(f, kvalid, px, py)
    alive, T_excl, logT, done = _transmittance(alpha, logT, done)
    w = jnp.where(alive, alpha * T_excl, 0.0)
    Cr = Cr + jnp.sum(w * f[6][:, None], axis=0)
    Cg = Cg + jnp.sum(w * f[7][:, None], axis=0)
    Cb = Cb + jnp.sum(w * f[8][:, None], axis=0)
    D = D + jnp.sum(w * f[9][:, None], axis=0)
    return logT, done, Cr, Cg, Cb, D


def bwd_chunk(f, kvalid, px, py, state, cot):
    """One chunk of the backward.

    state = (logT, done, cumg), each (P,); cot = (vr, vg, vb, vd, G, TvT), each (P,): cotangents of C and D,
    G = C . vC + D . vD and T_final * vT. Returns (10 gradient rows (B,), new state).

    Grouped form (the kernel's ``bwd_groups`` > 1): px, py, the state and cot are (groups, P / groups); each
    gradient row is then (B, groups), the partial sums over each group of pixels (summed over groups by the caller),
    so that the reductions stay inside a warp when a group is one warp's pixels.
    """
    logT, done, cumg = state
    vr, vg, vb, vd, G, TvT = cot
    mx, my, ca, cb, cc, op, r, g, b, z = f
    dx, dy, e, raw, alpha, ok = _alpha(f, kvalid, px, py)
    alive, T_excl, logT, done = _transmittance(alpha, logT, done)
    w = jnp.where(alive & ok, alpha * T_excl, 0.0)
    cdot = _b(r, px) * _p(vr) + _b(g, px) * _p(vg) + _b(b, px) * _p(vb) + _b(z, px) * _p(vd)
    gp = w * cdot
    rest = _p(G) + _p(TvT) - _p(cumg) - jnp.cumsum(gp, axis=0)  # colour behind i (+ the T term)
    dalpha = T_excl * cdot - rest / (1.0 - alpha)
    # Only pairs that were composited, on the unclamped branch of alpha = min(0.99, o exp(-power)).
    dalpha = jnp.where((w > 0.0) & (raw <= MAX_ALPHA), dalpha, 0.0)
    red = lambda x: jnp.sum(x, axis=-1)  # noqa: E731 - over the tile's pixels (or over each group's)
    col = (lambda v: v) if px.ndim == 1 else (lambda v: v[:, None])  # (B,) against the reduced (B,) / (B, groups)
    d_op = red(e * dalpha)
    dpow = -_b(op, px) * e * dalpha  # d alpha / d power = -o exp(-power)
    sx = red(dpow * dx)
    sy = red(dpow * dy)
    d_ca = 0.5 * red(dpow * dx * dx)
    d_cb = red(dpow * dx * dy)
    d_cc = 0.5 * red(dpow * dy * dy)
    d_mx = col(ca) * sx + col(cb) * sy  # d power / d mean = conic (mean - pixel)
    d_my = col(cb) * sx + col(cc) * sy
    d_r = red(w * _p(vr))
    d_g = red(w * _p(vg))
    d_b = red(w * _p(vb))
    d_z = red(w * _p(vd))
    cumg = cumg + jnp.sum(gp, axis=0)
    grads = (d_mx, d_my, d_ca, d_cb, d_cc, d_op, d_r, d_g, d_b, d_z)
    return grads, (logT, done, cumg)
