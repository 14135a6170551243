"""Nearest neighbours, squared Chamfer-L2 and kNN over point clouds, chunked so that 65k x 65k fits (pure jnp).

Distances are computed in the *difference form* sum_d (a_d - b_d)^2 (float32-accurate), never through the
matmul expansion |a|^2 + |b|^2 - 2 a.b, which cancels badly and on GPU runs in TF32 by default (10-bit mantissa:
errors ~5e-4 |a|^2, i.e. ~1e-4 m^2 in our 0.64 m box, more than the 1e-5 m^2 nearest-neighbour distances of a
dense cloud). The query set is split into chunks of ``chunk`` rows that ``lax.map`` visits in sequence; each
chunk's (chunk, M) distances are element-wise expressions that XLA fuses into the arg-min reduction, so nothing
N x M (nor chunk x M) is stored: on CPU a 65k x 65k ``chamfer_l2`` with its gradient compiles to ~2 MB of scratch.

Masks: ``mask_b`` False points are never matched (they may hold NaN). If no point of the target set is valid,
the nearest "distance" is +inf and the index 0 (no NaN). ``nearest_sq_dist`` has no query mask: every row of a
gets an answer (a non-finite row is searched as the origin) and callers drop the rows they do not want;
``chamfer_l2`` takes both masks and zeroes masked rows before anything is computed, so NaN there cannot leak
into the loss or its gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["nearest_sq_dist", "nearest_index", "chamfer_l2", "chamfer_l2_directional", "knn", "knn_with_sq_dist"]


def _check(points, name):
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")
    return points


def _mask(mask, n, name):
    if mask is None:
        return jnp.ones((n,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(mask.shape)}")
    return mask.astype(bool)


def _chunk(chunk, n) -> int:
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk <= 0:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    return int(min(chunk, max(n, 1)))


def _fdtype(*xs):
    return jnp.result_type(*[x.dtype for x in xs], jnp.float32)


def _sanitize(p, m):
    return jnp.where(m[:, None], p, 0)


def _map_chunks(fn, a, chunk):
    """Applies fn to (chunk, 3) row blocks of a (N, 3) (zero-padded at the end) and concatenates the outputs."""
    n = a.shape[0]
    nc = -(-n // chunk)
    pad = nc * chunk - n
    ap = jnp.pad(a, ((0, pad), (0, 0))).reshape(nc, chunk, 3)
    out = jax.lax.map(fn, ap)
    return jax.tree_util.tree_map(lambda x: x.reshape((nc * chunk,) + x.shape[2:])[:n], out)


def _sq_dists(q, b):
    """(c, M) squared distances in the difference form, written as three element-wise terms (not a sum over a
    size-3 axis, which is a reduction of its own) so that XLA fuses the whole expression into the consumer's
    arg-min reduction and never stores the (c, M) block."""
    d = (q[:, None, 0] - b[None, :, 0]) ** 2
    d = d + (q[:, None, 1] - b[None, :, 1]) ** 2
    return d + (q[:, None, 2] - b[None, :, 2]) ** 2


def nearest_index(a: jax.Array, b: jax.Array, mask_b: jax.Array | None = None, chunk: int = 4096) -> jax.Array:
    """(N,) int32 index into b of each a-point's nearest valid b-point (no gradient; see :func:`nearest_sq_dist`)."""
    a, b = _check(a, "a"), _check(b, "b")
    mb = _mask(mask_b, b.shape[0], "mask_b")
    dtype = _fdtype(a, b)
    a = jax.lax.stop_gradient(a.astype(dtype))
    b = jax.lax.stop_gradient(_sanitize(b.astype(dtype), mb))
    if b.shape[0] == 0:
        return jnp.zeros((a.shape[0],), jnp.int32)

    def fn(q):
        d = jnp.where(mb[None, :], _sq_dists(q, b), jnp.inf)
        return jnp.argmin(d, axis=-1).astype(jnp.int32)

    return _map_chunks(fn, jnp.where(jnp.isfinite(a), a, 0), _chunk(chunk, a.shape[0]))


def nearest_sq_dist(
    a: jax.Array, b: jax.Array, mask_b: jax.Array | None = None, chunk: int = 4096
) -> tuple[jax.Array, jax.Array]:
    """For every point of a, the squared distance to and the index of its nearest valid point of b.

    a: (N, 3); b: (M, 3) (same units, e.g. metres -> d2 in m^2); mask_b: (M,) bool or None; chunk: rows of a
    per ``lax.map`` step (static). Returns d2 (N,) float (exact difference form; +inf if b has no valid point)
    and idx (N,) int32. The index search runs under ``stop_gradient``; d2 is recomputed from the matched pairs,
    so its gradient w.r.t. a and b is that of min_b |a - b|^2 (piecewise), at O(N) cost.
    """
    a, b = _check(a, "a"), _check(b, "b")
    mb = _mask(mask_b, b.shape[0], "mask_b")
    idx = nearest_index(a, b, mb, chunk)
    dtype = _fdtype(a, b)
    if b.shape[0] == 0:
        return jnp.full((a.shape[0],), jnp.inf, dtype), idx
    bs = _sanitize(b.astype(dtype), mb)
    d2 = jnp.sum((a.astype(dtype) - bs[idx]) ** 2, axis=-1)
    return jnp.where(jnp.any(mb), d2, jnp.inf), idx


def _masked_mean(x, m):
    cnt = jnp.sum(m.astype(x.dtype))
    return jnp.sum(jnp.where(m, x, 0)) / jnp.maximum(cnt, 1)


def chamfer_l2_directional(
    a: jax.Array,
    b: jax.Array,
    mask_a: jax.Array | None = None,
    mask_b: jax.Array | None = None,
    chunk: int = 4096,
) -> jax.Array:
    """One direction of the squared Chamfer distance: masked mean over valid a of min_{valid b} |a - b|^2.

    Scalar; 0 if a has no valid point or b has none (a defined, NaN-free value for empty crops; the caller
    should count such cases). Differentiable w.r.t. a and b.
    """
    a, b = _check(a, "a"), _check(b, "b")
    ma = _mask(mask_a, a.shape[0], "mask_a")
    mb = _mask(mask_b, b.shape[0], "mask_b")
    dtype = _fdtype(a, b)
    a = _sanitize(a.astype(dtype), ma)  # masked rows may hold NaN: keep them out of values and gradients
    b = _sanitize(b.astype(dtype), mb)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return jnp.zeros((), dtype)
    idx = nearest_index(a, b, mb, chunk)
    d2 = jnp.sum((a - b[idx]) ** 2, axis=-1)
    ok = ma & jnp.any(mb)
    return _masked_mean(d2, ok)


def chamfer_l2(
    a: jax.Array,
    b: jax.Array,
    mask_a: jax.Array | None = None,
    mask_b: jax.Array | None = None,
    chunk: int = 4096,
) -> jax.Array:
    """Squared Chamfer-L2 (SnowflakeNet's ``cd_l2``, GEM3D Eq. 1), a scalar:

        mean_{a valid} min_{b valid} |a - b|^2  +  mean_{b valid} min_{a valid} |a - b|^2

    a: (N, 3), b: (M, 3), masks (N,) / (M,) bool or None. Units: squared input units (m^2 for metres).
    Summed over the two directions, not averaged. A direction with an empty source or target set contributes 0
    (never NaN). Nearest indices are found under ``stop_gradient`` and the loss is recomputed from matched
    pairs: same gradient as the min, O(N + M) memory for the backward pass.
    """
    return chamfer_l2_directional(a, b, mask_a, mask_b, chunk) + chamfer_l2_directional(b, a, mask_b, mask_a, chunk)


def knn_with_sq_dist(
    query: jax.Array, points: jax.Array, k: int, mask: jax.Array | None = None, chunk: int = 1024
) -> tuple[jax.Array, jax.Array]:
    """The k nearest valid points of every query point, nearest first.

    query (N, 3), points (M, 3), mask (M,) bool or None, k static. Returns idx (N, k) int32 and d2 (N, k)
    squared distances (difference form). A query that is itself in ``points`` gets itself first (distance 0).
    If fewer than k points are valid, the missing slots repeat the nearest index with d2 = +inf. k rounds of
    arg-min + knock-out per chunk of ``chunk`` query rows (cheaper than a full sort / ``top_k`` on GPU); the
    (chunk, M) distance block is materialised, so keep chunk * M moderate (default 1024 rows).
    No gradient flows through the indices; d2 is recomputed from matched pairs (differentiable).
    """
    query, points = _check(query, "query"), _check(points, "points")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k <= 0:
        raise ValueError(f"k must be a positive int, got {k!r}")
    k = int(k)
    m = points.shape[0]
    if m == 0:
        raise ValueError("knn: points is empty (M = 0)")
    mk = _mask(mask, m, "mask")
    dtype = _fdtype(query, points)
    q = query.astype(dtype)
    p = _sanitize(points.astype(dtype), mk)
    qs, ps = jax.lax.stop_gradient(jnp.where(jnp.isfinite(q), q, 0)), jax.lax.stop_gradient(p)
    cols = jnp.arange(m)

    def fn(qc):
        d = jnp.where(mk[None, :], _sq_dists(qc, ps), jnp.inf)
        ids, found = [], []
        for _ in range(k):  # k is small and static (8-16): unrolled
            j = jnp.argmin(d, axis=-1)
            dj = jnp.take_along_axis(d, j[:, None], axis=-1)[:, 0]
            ids.append(j)
            found.append(jnp.isfinite(dj))
            d = jnp.where(cols[None, :] == j[:, None], jnp.inf, d)
        return jnp.stack(ids, -1).astype(jnp.int32), jnp.stack(found, -1)

    idx, found = _map_chunks(fn, qs, _chunk(chunk, q.shape[0]))
    idx = jnp.where(found, idx, idx[:, :1])
    d2 = jnp.sum((q[:, None, :] - p[idx]) ** 2, axis=-1)
    return idx, jnp.where(found, d2, jnp.inf)


def knn(query: jax.Array, points: jax.Array, k: int, mask: jax.Array | None = None, chunk: int = 1024) -> jax.Array:
    """(N, k) int32 indices of the k nearest valid points, nearest first (see :func:`knn_with_sq_dist`)."""
    return knn_with_sq_dist(query, points, k, mask, chunk)[0]
