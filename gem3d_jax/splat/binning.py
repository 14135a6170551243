"""Tile binning: (view, Gaussian) pairs -> depth-sorted per-tile lists in one static-size buffer.

One scene at a time (vmap for a batch). Steps, all with static shapes:
1. The tile rectangle each projected Gaussian covers (gsplat: floor/ceil of (mean -/+ radius) / tile).
2. Per view, the Gaussians sorted by centre depth (one batched uint32 sort; positive floats sort as their bits).
3. The intersections are laid out depth-rank-major (rank 0 of every view, then rank 1, ...) into a buffer of
   ``max_intersections`` slots: an exclusive cumsum of the tile counts gives each (rank, view) its first slot,
   a scatter-max + cummax gives each slot its owner. If the buffer is too small, the slots past its end are
   dropped: these are the farthest Gaussians (of every view alike), counted in ``overflow``.
4. Key = (view * tiles_per_view + tile) << rank_bits | depth_rank in uint32 (exact: no depth quantisation,
   never 64-bit keys), one ``lax.sort_key_val``; tile ranges by ``searchsorted``.
5. Each tile keeps at most ``tile_capacity`` entries of its list: the nearest ones; the rest count in
   ``overflow`` too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from gem3d_jax.splat.projection import Projected
from gem3d_jax.splat.types import NUM_FEATURES

# Extra zero columns after the intersection table so that every chunked read start + B stays in bounds.
PAD = 128


class Bins(NamedTuple):
    """Per-scene tile lists.

    feats: (F, L + PAD) float per-intersection features (``types.FEATURES``), sorted by (view, tile, depth).
    start: (G,) int32 first slot of each tile's list (G = V * tiles_per_view, view-major, row-major tiles).
    count: (G,) int32 list lengths, at most ``tile_capacity``.
    tile_of: (L,) int32 tile of each slot (G for unused slots).
    overflow: (V,) int32 dropped intersections per view; max_count: (V,) int32 longest list per view;
    wanted: (V,) int32 intersections per view before any drop.
    """

    feats: jax.Array
    start: jax.Array
    count: jax.Array
    tile_of: jax.Array
    overflow: jax.Array
    max_count: jax.Array
    wanted: jax.Array


def key_bits(num_views: int, tiles_per_view: int, num_gaussians: int) -> tuple[int, int]:
    """(tile_bits, rank_bits) of the uint32 sort key; raises ValueError if they exceed 32 bits."""
    G = num_views * tiles_per_view
    rank_bits = max(1, math.ceil(math.log2(max(num_gaussians, 2))))
    tile_bits = max(1, math.ceil(math.log2(G + 1)))  # + 1: the sentinel tile G marks unused slots
    if tile_bits + rank_bits > 32:
        raise ValueError(
            f"sort key needs {tile_bits} tile bits ({num_views} views x {tiles_per_view} tiles) + {rank_bits} "
            f"depth-rank bits ({num_gaussians} Gaussians) > 32; render fewer views per call or fewer Gaussians"
        )
    return tile_bits, rank_bits


def tile_rects(proj: Projected, height: int, width: int, tile_size: int):
    """Per (view, Gaussian) tile rectangle [tx0, tx1) x [ty0, ty1) (int32, each (V, N)) and its tile count."""
    f_sg = lax.stop_gradient(proj.feats)
    mx, my = f_sg[0], f_sg[1]
    rx, ry = proj.radius[0], proj.radius[1]
    tiles_x = -(-width // tile_size)
    tiles_y = -(-height // tile_size)
    ts = float(tile_size)
    tx0 = jnp.clip(jnp.floor((mx - rx) / ts), 0, tiles_x).astype(jnp.int32)
    tx1 = jnp.clip(jnp.ceil((mx + rx) / ts), 0, tiles_x).astype(jnp.int32)
    ty0 = jnp.clip(jnp.floor((my - ry) / ts), 0, tiles_y).astype(jnp.int32)
    ty1 = jnp.clip(jnp.ceil((my + ry) / ts), 0, tiles_y).astype(jnp.int32)
    cnt = jnp.where(proj.valid, (tx1 - tx0) * (ty1 - ty0), 0)
    return tx0, tx1, ty0, ty1, cnt


def tile_histogram(proj: Projected, height: int, width: int, tile_size: int):
    """(V, tiles_y, tiles_x) int32 list length of every tile (2D difference array + cumsums; for sizing)."""
    tx0, tx1, ty0, ty1, cnt = tile_rects(proj, height, width, tile_size)
    V, N = cnt.shape
    tiles_x = -(-width // tile_size)
    tiles_y = -(-height // tile_size)
    on = (cnt > 0).astype(jnp.int32)
    v = jnp.broadcast_to(jnp.arange(V)[:, None], (V, N))
    d = jnp.zeros((V, tiles_y + 1, tiles_x + 1), jnp.int32)
    d = d.at[v, ty0, tx0].add(on).at[v, ty0, tx1].add(-on).at[v, ty1, tx0].add(-on).at[v, ty1, tx1].add(on)
    return jnp.cumsum(jnp.cumsum(d, axis=1), axis=2)[:, :tiles_y, :tiles_x]


def bin_gaussians(
    proj: Projected,
    height: int,
    width: int,
    *,
    tile_size: int,
    tile_capacity: int,
    max_intersections: int,
) -> Bins:
    """Builds the depth-sorted tile lists of one scene from its projection (see module docstring)."""
    F, V, N = proj.feats.shape
    assert F == NUM_FEATURES
    tiles_x = -(-width // tile_size)
    tiles_y = -(-height // tile_size)
    T = tiles_x * tiles_y
    G = V * T
    L = max_intersections
    _, rank_bits = key_bits(V, T, N)

    f_sg = lax.stop_gradient(proj.feats)
    tx0, tx1, ty0, _, cnt = tile_rects(proj, height, width, tile_size)  # (V, N) each
    wx = tx1 - tx0

    # Depth order per view (centre z; culled ones last).
    zbits = lax.bitcast_convert_type(f_sg[9].astype(jnp.float32), jnp.uint32)
    zkey = jnp.where(proj.valid, zbits, jnp.uint32(0xFFFFFFFF))
    iota = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (V, N))
    _, order = lax.sort_key_val(zkey, iota, dimension=1)  # (V, N): Gaussian id at each depth rank

    # Rank-major flat layout: entry j = rank * V + view.
    order_t = order.T.reshape(-1)  # (N * V,)
    view_j = jnp.tile(jnp.arange(V, dtype=jnp.int32), N)
    take = lambda a: a[view_j, order_t]  # noqa: E731
    c_j, tx0_j, ty0_j, wx_j = take(cnt), take(tx0), take(ty0), take(wx)
    end_j = jnp.cumsum(c_j)
    start_j = end_j - c_j
    total = end_j[-1]

    marker = jnp.full((L,), -1, jnp.int32)
    marker = marker.at[jnp.where(c_j > 0, start_j, L)].max(jnp.arange(N * V, dtype=jnp.int32), mode="drop")
    owner = lax.cummax(marker, axis=0)
    slot = jnp.arange(L, dtype=jnp.int32)
    live = (slot < total) & (owner >= 0)
    own = jnp.maximum(owner, 0)
    local = slot - start_j[own]
    w_own = jnp.maximum(wx_j[own], 1)
    tile_x = tx0_j[own] + local % w_own
    tile_y = ty0_j[own] + local // w_own
    v_own = own % V
    r_own = own // V
    g_own = v_own * T + tile_y * tiles_x + tile_x
    key = jnp.where(
        live,
        (g_own.astype(jnp.uint32) << rank_bits) | r_own.astype(jnp.uint32),
        jnp.uint32(G) << rank_bits,
    )
    val = jnp.where(live, v_own * N + order_t[own], V * N)
    skey, sval = lax.sort_key_val(key, val)

    bounds = jnp.searchsorted(skey, jnp.arange(G + 1, dtype=jnp.uint32) << rank_bits).astype(jnp.int32)
    start = bounds[:-1]
    full_count = bounds[1:] - bounds[:-1]
    count = jnp.minimum(full_count, tile_capacity)
    tile_of = (skey >> rank_bits).astype(jnp.int32)

    dropped_buf = jnp.clip(end_j - L, 0, c_j).reshape(N, V).sum(0)
    dropped_tile = (full_count - count).reshape(V, T).sum(1)
    overflow = (dropped_buf + dropped_tile).astype(jnp.int32)
    max_count = full_count.reshape(V, T).max(1).astype(jnp.int32)

    feats_flat = proj.feats.reshape(F, V * N)
    feats = feats_flat.at[:, sval].get(mode="fill", fill_value=0.0)
    feats = jnp.pad(feats, ((0, 0), (0, PAD)))
    wanted = c_j.reshape(N, V).sum(0).astype(jnp.int32)
    return Bins(feats=feats, start=start, count=count, tile_of=tile_of, overflow=overflow, max_count=max_count,
                wanted=wanted)
