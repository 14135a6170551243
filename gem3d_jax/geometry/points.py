"""Depth <-> world points, projection, and the scene-bounds test (pure jnp).

Camera convention (``gem3d_jax.geometry.camera``, docs/CONTRACTS.md §3): OpenCV pinhole, x right, y down, z forward; pixel (row i, column j)
samples the image point (u, v) = (j + 0.5, i + 0.5); u = fx x / z + cx, v = fy y / z + cy; depth is metric
z-depth, 0 where nothing was hit. ``cam2world`` (4, 4) maps camera to world coordinates.

``bounds`` everywhere is a (2, 3) array, row 0 the minimum corner and row 1 the maximum (``geometry.bounds``
converts the other forms; a ``Bounds`` is accepted too). The box is closed: points on its faces are inside.

The point samplers (``farthest_point_sample``, ``fps_numpy``, ``random_subsample``) live in
``gem3d_jax.geometry.sample`` and are re-exported here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax.geometry.bounds import Bounds
from gem3d_jax.geometry.sample import farthest_point_sample, fps_numpy, random_subsample

__all__ = [
    "backproject",
    "backproject_views",
    "project",
    "in_bounds",
    "check_bounds",
    "farthest_point_sample",
    "fps_numpy",
    "random_subsample",
]


def _float_dtype(*xs):
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs], jnp.float32)


def check_bounds(bounds) -> jax.Array:
    """Validates a (2, 3) [min; max] box (values too, when concrete) and returns it as a jnp array.

    Raises ValueError naming the bad shape or the axis whose max <= min. A ``Bounds`` is converted first.
    """
    b = jnp.asarray(bounds.array() if isinstance(bounds, Bounds) else bounds)
    if b.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3) = [min; max], got {tuple(b.shape)}")
    try:
        bn = np.asarray(b)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        bn = None  # traced bounds (inside jit): only the shape can be checked
    if bn is not None:
        if not np.all(np.isfinite(bn)):
            raise ValueError(f"bounds must be finite, got {bn.tolist()}")
        bad = np.nonzero(bn[1] <= bn[0])[0]
        if bad.size:
            ax = int(bad[0])
            raise ValueError(f"bounds max must exceed min on every axis; axis {ax} has [min, max] {bn[:, ax].tolist()}")
    return b


def _check_K_pose(K, cam2world, batch: tuple[int, ...] = ()) -> None:
    if K.shape != batch + (3, 3):
        raise ValueError(f"K must have shape {batch + (3, 3)}, got {tuple(K.shape)}")
    if cam2world.shape != batch + (4, 4):
        raise ValueError(f"cam2world must have shape {batch + (4, 4)}, got {tuple(cam2world.shape)}")


def _backproject(depth, K, cam2world):
    dtype = _float_dtype(depth, K, cam2world)
    depth = depth.astype(dtype)
    K = K.astype(dtype)
    cam2world = cam2world.astype(dtype)
    h, w = depth.shape
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0)  # invalid pixels back-project to the camera centre (finite, masked out)
    u = jnp.arange(w, dtype=dtype) + 0.5
    v = jnp.arange(h, dtype=dtype) + 0.5
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v[:, None] - cy) * z / fy
    x = ((u[None, :] - cx) * z - s * y) / fx  # s (skew) is 0 for our cameras; kept for a general K
    pc = jnp.stack([x, y, z], axis=-1)
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    pw = jnp.einsum("ij,hwj->hwi", R, pc, precision=jax.lax.Precision.HIGHEST) + t
    return pw, valid


def backproject(depth: jax.Array, K: jax.Array, cam2world: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Back-projects a z-depth image to world points.

    depth: (H, W) metres (0, negative, NaN or Inf = no hit); K: (3, 3); cam2world: (4, 4).
    Returns points (H, W, 3) world metres and valid (H, W) bool (depth > 0 and finite). Pixel (i, j) is the
    image point (j + 0.5, i + 0.5): x = (u - cx) z / fx, y = (v - cy) z / fy. Invalid pixels get the camera
    centre (finite) so downstream arithmetic never sees NaN; always combine with ``valid``.
    """
    depth, K, cam2world = jnp.asarray(depth), jnp.asarray(K), jnp.asarray(cam2world)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {tuple(depth.shape)}")
    _check_K_pose(K, cam2world)
    return _backproject(depth, K, cam2world)


def backproject_views(depth: jax.Array, K: jax.Array, cam2world: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`backproject` over V views: depth (V, H, W), K (V, 3, 3), cam2world (V, 4, 4)
    -> points (V, H, W, 3) world metres, valid (V, H, W) bool."""
    depth, K, cam2world = jnp.asarray(depth), jnp.asarray(K), jnp.asarray(cam2world)
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (V, H, W), got {tuple(depth.shape)}")
    _check_K_pose(K, cam2world, (depth.shape[0],))
    return jax.vmap(_backproject)(depth, K, cam2world)


def project(points: jax.Array, K: jax.Array, cam2world: jax.Array, eps: float = 1e-8) -> tuple[jax.Array, jax.Array]:
    """Projects world points into one camera.

    points: (N, 3) (or (..., 3)) world metres; K (3, 3); cam2world (4, 4). Returns uv (..., 2) in the
    continuous image frame (pixel (i, j) covers [j, j+1) x [i, i+1); its centre is (j + 0.5, i + 0.5)) and
    z (...,) the camera z-depth in metres. Points with z <= eps (behind or at the camera) get uv computed with
    z clamped to eps: finite but meaningless, so mask them with ``z > 0`` (we chose finiteness over NaN).
    """
    points, K, cam2world = jnp.asarray(points), jnp.asarray(K), jnp.asarray(cam2world)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    _check_K_pose(K, cam2world)
    dtype = _float_dtype(points, K, cam2world)
    points, K, cam2world = points.astype(dtype), K.astype(dtype), cam2world.astype(dtype)
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    hi = jax.lax.Precision.HIGHEST
    pc = jnp.einsum("ji,...j->...i", R, points - t, precision=hi)  # R^T (p - t)
    z = pc[..., 2]
    zs = jnp.where(z > eps, z, eps)
    uvw = jnp.einsum("ij,...j->...i", K, pc, precision=hi)
    uv = uvw[..., :2] / zs[..., None]
    return uv, z


def in_bounds(points: jax.Array, bounds) -> jax.Array:
    """points (..., 3), bounds (2, 3) -> (...,) bool, True where min <= p <= max on all three axes (closed box)."""
    points = jnp.asarray(points)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    b = check_bounds(bounds).astype(_float_dtype(points))
    return jnp.all((points >= b[0]) & (points <= b[1]), axis=-1)
