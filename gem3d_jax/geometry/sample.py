"""Point-cloud subsampling to a static size: farthest point sampling (device and host) and random subsampling.

All samplers return ``(idx (n,) int32, valid (n,) bool)``: the first ``min(n, #valid)`` entries are distinct
indices of valid (unmasked) input points, ``valid`` is True exactly there, and the tail (when fewer than ``n``
points are valid) repeats ``idx[0]`` and is marked invalid. With no valid point at all, ``idx`` is all 0 and
``valid`` all False. Nothing here produces NaN, whatever the masked points hold (NaN or Inf included).

FPS start point (PointNet++ draws it at random, pytorch3d defaults to index 0; we choose): ``start_index=None``
starts at the *first valid* point (lowest index with ``mask`` True), deterministic, which is what data
preparation wants; an int starts there (falling back to the first valid point if that one is masked); a
``jax.random`` key starts at a uniformly drawn valid point.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["farthest_point_sample", "fps_numpy", "random_subsample"]


def _check_points(points, name: str = "points") -> None:
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")


def _check_n(n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"n (number of samples) must be a positive Python int, got {n!r}")
    return int(n)


def _default_mask(mask, num: int):
    if mask is None:
        return jnp.ones((num,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (num,):
        raise ValueError(f"mask must have shape ({num},), got {tuple(mask.shape)}")
    return mask.astype(bool)


def _is_key(x) -> bool:
    if x is None or isinstance(x, (int, np.integer)):
        return False
    x = jnp.asarray(x) if not isinstance(x, jax.Array) else x
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return True
    return x.dtype == jnp.uint32 and x.shape == (2,)  # raw (legacy) key


def _pad_tail(idx: jax.Array, count: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    valid = jnp.arange(n) < count
    idx = jnp.where(valid, idx, idx[0]).astype(jnp.int32)
    return idx, valid


def farthest_point_sample(
    points: jax.Array, mask: jax.Array | None, n: int, start_index=None
) -> tuple[jax.Array, jax.Array]:
    """Greedy farthest point sampling of ``n`` (static) of the valid points.

    points: (N, 3) float (any units; squared Euclidean distances are used). mask: (N,) bool, True = may be
    chosen (None = all). start_index: None (first valid point), an int / int scalar array, or a
    ``jax.random`` key (uniform valid start). Returns idx (n,) int32 and valid (n,) bool, see the module
    docstring for the padding rule. O(n N) work in a ``lax.fori_loop`` with a running min-distance; jit it
    with ``n`` static, ``vmap`` it over a batch.
    """
    points = jnp.asarray(points)
    _check_points(points)
    n = _check_n(n)
    num = points.shape[0]
    mask = _default_mask(mask, num)
    dtype = jnp.result_type(points.dtype, jnp.float32)
    # Masked points may hold anything; zero them so no NaN/Inf enters the arithmetic.
    pts = jnp.where(mask[:, None], points.astype(dtype), 0)
    count = jnp.sum(mask.astype(jnp.int32))
    first_valid = jnp.argmax(mask)
    if start_index is None:
        start = first_valid
    elif _is_key(start_index):
        u = jax.random.uniform(start_index, (num,))
        start = jnp.argmax(jnp.where(mask, u, -1.0))
    else:
        s = jnp.asarray(start_index, jnp.int32)
        if s.ndim != 0:
            raise ValueError(f"start_index must be None, a scalar int or a PRNG key, got shape {s.shape}")
        s = jnp.clip(s, 0, num - 1)
        start = jnp.where(mask[s], s, first_valid)
    start = start.astype(jnp.int32)

    # Running min squared distance to the chosen set: +inf for valid not-yet-seen points, -inf for masked ones
    # (never chosen while a valid unchosen point remains), -1 for chosen ones (so duplicates of a chosen point,
    # at distance 0, are still preferred over re-choosing it).
    dist = jnp.where(mask, jnp.inf, -jnp.inf).astype(dtype)
    idx = jnp.zeros((n,), jnp.int32).at[0].set(start)

    def body(i, carry):
        dist, idx, last = carry
        d = jnp.sum((pts - pts[last]) ** 2, axis=-1)
        dist = jnp.where(dist >= 0, jnp.minimum(dist, d), dist)
        dist = dist.at[last].set(-1.0)
        nxt = jnp.argmax(dist).astype(jnp.int32)
        return dist, idx.at[i].set(nxt), nxt

    _, idx, _ = jax.lax.fori_loop(1, n, body, (dist, idx, start))
    return _pad_tail(idx, count, n)


def fps_numpy(points, mask, n: int, start_index=None) -> tuple[np.ndarray, np.ndarray]:
    """Host (numpy) farthest point sampling with the same semantics as :func:`farthest_point_sample`.

    points: (..., N, 3) float (leading batch axes are vectorised over); mask: (..., N) bool or None;
    start_index: None (first valid point), an int, or a ``np.random.Generator`` (uniform valid start, one draw
    per batch element). Distances are computed in the points' float dtype (float32 in, float32 maths), so
    results match the device version on the same float32 input. Returns idx (..., n) int32, valid (..., n) bool.
    For data preparation (ground-truth subsets computed once per frame); the loop is over the ``n`` samples only.
    """
    pts = np.asarray(points)
    if pts.ndim < 2 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., N, 3), got {pts.shape}")
    n = _check_n(n)
    batch_shape, num = pts.shape[:-2], pts.shape[-2]
    if not np.issubdtype(pts.dtype, np.floating):
        pts = pts.astype(np.float32)
    pts = pts.reshape((-1, num, 3))
    b = pts.shape[0]
    if mask is None:
        m = np.ones((b, num), bool)
    else:
        m = np.asarray(mask, bool)
        if m.shape != batch_shape + (num,):
            raise ValueError(f"mask must have shape {batch_shape + (num,)}, got {m.shape}")
        m = m.reshape((b, num))
    pts = np.where(m[..., None], pts, 0).astype(pts.dtype)
    count = m.sum(-1)
    first_valid = np.argmax(m, axis=-1)
    rows = np.arange(b)
    if start_index is None:
        start = first_valid
    elif isinstance(start_index, np.random.Generator):
        u = start_index.random((b, num))
        start = np.argmax(np.where(m, u, -1.0), axis=-1)
    else:
        s = int(start_index)
        s = min(max(s, 0), num - 1)
        start = np.where(m[:, s], s, first_valid)
    dist = np.where(m, np.inf, -np.inf).astype(pts.dtype)
    idx = np.zeros((b, n), np.int64)
    idx[:, 0] = start
    last = start
    for i in range(1, n):
        d = np.sum((pts - pts[rows, last][:, None, :]) ** 2, axis=-1)
        dist = np.where(dist >= 0, np.minimum(dist, d), dist)
        dist[rows, last] = -1.0
        last = np.argmax(dist, axis=-1)
        idx[:, i] = last
    valid = np.arange(n)[None, :] < count[:, None]
    idx = np.where(valid, idx, idx[:, :1]).astype(np.int32)
    return idx.reshape(batch_shape + (n,)), valid.reshape(batch_shape + (n,))


def random_subsample(key: jax.Array, mask: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """Uniform sampling of ``n`` (static) distinct valid points, without replacement.

    key: a ``jax.random`` key; mask: (N,) bool. Returns idx (n,) int32, valid (n,) bool with the same padding
    rule as FPS (valid first, tail repeats ``idx[0]``). The cheap alternative to FPS (one ``top_k`` over N
    uniform keys instead of n sequential passes); ``n`` may exceed N (the excess is invalid).
    """
    mask = jnp.asarray(mask)
    if mask.ndim != 1:
        raise ValueError(f"mask must have shape (N,), got {tuple(mask.shape)}")
    n = _check_n(n)
    mask = mask.astype(bool)
    num = mask.shape[0]
    u = jax.random.uniform(key, (num,))
    scores = jnp.where(mask, u, -1.0)
    k = min(n, num)
    _, idx = jax.lax.top_k(scores, k)
    if k < n:
        idx = jnp.concatenate([idx, jnp.zeros((n - k,), idx.dtype)])
    count = jnp.sum(mask.astype(jnp.int32))
    return _pad_tail(idx.astype(jnp.int32), count, n)
