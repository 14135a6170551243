"""Voxel grids over the scene bounds: voxelisation (scatter-mean), trilinear sampling, pooling (pure jnp).

Grid convention (docs/CONTRACTS.md §1): volumes are channels-last ``(Dx, Dy, Dz, C)`` with axes (x, y, z) of the
world; voxel (i, j, k) covers ``[min + idx * s, min + (idx + 1) * s)`` with ``s = (max - min) / D`` and has its
centre at ``min + (idx + 0.5) * s``. The flat id of voxel (i, j, k) is ``(i * Dy + j) * Dz + k`` (C order of
``volume.reshape(-1, C)``), the order the policy's flattened translation heatmap uses. ``D`` is a Python int
(cubic grid) or a 3-tuple (Dx, Dy, Dz); it is static everywhere.

Bounds are closed: a point exactly on the max face is inside and falls in the last voxel (index clipped to
D - 1); points outside the bounds (or masked, or non-finite) are dropped by the voxelisers.

Trilinear sampling follows ``torch.nn.functional.grid_sample(mode='bilinear', align_corners=False)``: the
sample grid's nodes are the voxel *centres*; ``padding_mode='zeros'`` (torch's default, and what GEM3D's
``F.grid_sample`` calls get) blends with zeros outside the outermost centres, so a point between the last
centre and the bounds face gets a partially zero-weighted value; ``'border'`` clamps to the edge voxels.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax.geometry.points import check_bounds, in_bounds

__all__ = [
    "OCCUPANCY_CHANNELS",
    "grid_dims",
    "voxel_size",
    "voxel_coords",
    "flat_voxel_index",
    "unflatten_voxel_index",
    "voxel_centers",
    "voxel_index_to_world",
    "world_to_normalized",
    "scatter_mean",
    "occupancy_volume",
    "point_moments",
    "feature_volume",
    "trilinear_sample",
    "trilinear_sample_normalized",
    "patchify_mean",
    "adaptive_avg_pool3d",
]

# Channel layout of occupancy_volume's 10 channels.
OCCUPANCY_CHANNELS: dict[str, slice] = {
    "rgb": slice(0, 3),  # mean colour, in [-1, 1] by default (PerAct), 0 where empty
    "xyz": slice(3, 6),  # mean world point, metres, 0 where empty
    "index": slice(6, 9),  # voxel index / D per axis, in [0, (D-1)/D], in every voxel (empty too)
    "occupancy": slice(9, 10),  # 1 where at least one point fell, else 0
}

_HI = jax.lax.Precision.HIGHEST


def grid_dims(D) -> tuple[int, int, int]:
    """A static grid size: int D -> (D, D, D); a 3-sequence of positive ints passes through. ValueError otherwise."""
    if isinstance(D, (int, np.integer)) and not isinstance(D, bool):
        dims = (int(D),) * 3
    elif isinstance(D, Sequence) and len(D) == 3 and all(isinstance(d, (int, np.integer)) for d in D):
        dims = tuple(int(d) for d in D)
    else:
        raise ValueError(f"grid size D must be a positive int or a 3-tuple of ints, got {D!r}")
    if min(dims) <= 0:
        raise ValueError(f"grid size D must be positive, got {D!r}")
    return dims  # type: ignore[return-value]


def _fdtype(*xs):
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs], jnp.float32)


def voxel_size(bounds, D) -> jax.Array:
    """(3,) voxel edge lengths (max - min) / D, metres."""
    b = check_bounds(bounds)
    b = b.astype(_fdtype(b))
    return (b[1] - b[0]) / jnp.asarray(grid_dims(D), b.dtype)


def _continuous_index(points, bounds, dims):
    """Continuous voxel coordinate: 0 at the min face, D at the max face (voxel idx covers [idx, idx+1))."""
    dtype = _fdtype(points)
    b = check_bounds(bounds).astype(dtype)
    scale = jnp.asarray(dims, dtype) / (b[1] - b[0])
    return (points.astype(dtype) - b[0]) * scale


def voxel_coords(points: jax.Array, bounds, D) -> tuple[jax.Array, jax.Array]:
    """World points -> voxel indices.

    points: (..., 3) world metres; bounds (2, 3); D static. Returns ijk (..., 3) int32, clipped to [0, D-1]
    (so every index is usable), and inside (...,) bool = the point lies in the closed bounds box (and is finite).
    """
    points = jnp.asarray(points)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    dims = grid_dims(D)
    inside = in_bounds(points, bounds)
    f = _continuous_index(jnp.where(jnp.isfinite(points), points, 0), bounds, dims)  # NaN/Inf -> 0 (inside False)
    hi = jnp.asarray(dims, f.dtype) - 1
    ijk = jnp.clip(jnp.floor(f), 0, hi).astype(jnp.int32)  # clip in float first: no int overflow
    return ijk, inside


def flat_voxel_index(ijk: jax.Array, D) -> jax.Array:
    """ijk (..., 3) int -> (...,) int32 flat id (i * Dy + j) * Dz + k (C order of a (Dx, Dy, Dz) grid)."""
    dx, dy, dz = grid_dims(D)
    ijk = jnp.asarray(ijk).astype(jnp.int32)
    return (ijk[..., 0] * dy + ijk[..., 1]) * dz + ijk[..., 2]


def unflatten_voxel_index(flat: jax.Array, D) -> jax.Array:
    """Inverse of :func:`flat_voxel_index`: (...,) int -> (..., 3) int32."""
    dx, dy, dz = grid_dims(D)
    flat = jnp.asarray(flat).astype(jnp.int32)
    return jnp.stack([flat // (dy * dz), (flat // dz) % dy, flat % dz], axis=-1)


def voxel_index_to_world(ijk: jax.Array, bounds, D) -> jax.Array:
    """ijk (..., 3) int (or float) -> (..., 3) world metres of the voxel centres min + (idx + 0.5) * size / D."""
    dims = grid_dims(D)
    b = check_bounds(bounds)
    b = b.astype(_fdtype(b))
    s = (b[1] - b[0]) / jnp.asarray(dims, b.dtype)
    return b[0] + (jnp.asarray(ijk).astype(b.dtype) + 0.5) * s


def voxel_centers(bounds, D) -> jax.Array:
    """(Dx, Dy, Dz, 3) world coordinates of every voxel centre."""
    dims = grid_dims(D)
    ijk = jnp.stack(jnp.meshgrid(*[jnp.arange(d) for d in dims], indexing="ij"), axis=-1)
    return voxel_index_to_world(ijk, bounds, dims)


def world_to_normalized(points: jax.Array, bounds) -> jax.Array:
    """World points (..., 3) -> grid_sample coordinates (..., 3): -1 at the min face, +1 at the max face
    (align_corners=False: the faces, not the outer voxel centres, map to +-1), axis order (x, y, z)."""
    points = jnp.asarray(points)
    dtype = _fdtype(points)
    b = check_bounds(bounds).astype(dtype)
    return 2.0 * (points.astype(dtype) - b[0]) / (b[1] - b[0]) - 1.0


def _check_cloud(points, name_v, values, mask):
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    n = points.shape[0]
    values = jnp.asarray(values)
    if values.ndim != 2 or values.shape[0] != n:
        raise ValueError(f"{name_v} must have shape ({n}, C), got {tuple(values.shape)}")
    if mask is None:
        mask = jnp.ones((n,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"mask must have shape ({n},), got {tuple(mask.shape)}")
    return points, values, mask.astype(bool)


def scatter_mean(
    points: jax.Array, values: jax.Array, mask: jax.Array | None, bounds, D
) -> tuple[jax.Array, jax.Array]:
    """Mean of per-point values in each voxel.

    points: (N, 3) world metres; values: (N, C); mask: (N,) bool or None; bounds (2, 3); D static.
    Returns volume (Dx, Dy, Dz, C) (float, the mean; 0 in empty voxels) and counts (Dx, Dy, Dz) float32
    (number of points per voxel). Masked points and points outside the bounds are dropped (they go to a
    spare segment that is cut off, so NaN/Inf in dropped points cannot leak). Linear in ``values``, hence
    differentiable w.r.t. them (not w.r.t. the assignment of points to voxels). One ``jax.ops.segment_sum``
    over flat voxel ids.
    """
    points, values, mask = _check_cloud(points, "values", values, mask)
    dims = grid_dims(D)
    nvox = dims[0] * dims[1] * dims[2]
    ijk, inside = voxel_coords(points, bounds, dims)
    keep = mask & inside
    seg = jnp.where(keep, flat_voxel_index(ijk, dims), nvox)
    dtype = _fdtype(values)
    vals = jnp.where(keep[:, None], values.astype(dtype), 0)
    sums = jax.ops.segment_sum(vals, seg, num_segments=nvox + 1)[:nvox]
    counts = jax.ops.segment_sum(keep.astype(jnp.float32), seg, num_segments=nvox + 1)[:nvox]
    mean = sums / jnp.maximum(counts, 1.0).astype(dtype)[:, None]
    return mean.reshape(dims + (values.shape[1],)), counts.reshape(dims)


def occupancy_volume(
    points: jax.Array, rgb: jax.Array, mask: jax.Array | None, bounds, D, *, normalize_rgb: bool = True
) -> jax.Array:
    """PerAct's 10-channel voxel grid (docs/PAPER.md §2.2), channels-last (Dx, Dy, Dz, 10).

    points: (N, 3) world metres; rgb: (N, 3) in [0, 1]; mask (N,) bool or None. Channels (``OCCUPANCY_CHANNELS``):
    [0:3] mean colour, mapped to [-1, 1] by ``2 rgb - 1`` before averaging (PerAct's ``_norm_rgb``;
    ``normalize_rgb=False`` keeps [0, 1]); [3:6] mean world xyz in metres (raw, as PerAct); [6:9] voxel index / D
    per axis, in [0, (D-1)/D], present in every voxel, empty ones too (PerAct's index grid); [9] occupancy
    (1 if any point fell in the voxel). Empty voxels: colour 0, xyz 0, index as everywhere, occupancy 0, as PerAct.
    Channel order: ours is [rgb, xyz, index, occ]; PerAct's tensor is [xyz, rgb, index, occ] (irrelevant to a
    learned 1x1 conv, but mind it if porting PerAct visualisation code).
    """
    points, rgb, mask = _check_cloud(points, "rgb", rgb, mask)
    if rgb.shape[1] != 3:
        raise ValueError(f"rgb must have shape (N, 3), got {tuple(rgb.shape)}")
    dims = grid_dims(D)
    dtype = _fdtype(points, rgb)
    col = rgb.astype(dtype)
    if normalize_rgb:
        col = 2.0 * col - 1.0
    vals = jnp.concatenate([col, points.astype(dtype)], axis=-1)
    mean, counts = scatter_mean(points, vals, mask, bounds, dims)
    occ = (counts > 0).astype(dtype)[..., None]
    grids = jnp.meshgrid(*[jnp.arange(d, dtype=dtype) / d for d in dims], indexing="ij")
    index = jnp.stack(grids, axis=-1)
    return jnp.concatenate([mean, index, occ], axis=-1)


def point_moments(points: jax.Array, mask: jax.Array | None, bounds, D) -> jax.Array:
    """(Dx, Dy, Dz, 6): the spread of the points inside each voxel, 12 x their covariance in voxel units, channels
    [xx, yy, zz, xy, xz, yz]; 0 in empty voxels and in voxels holding one point.

    Ours (PerAct's 10 channels carry the in-voxel mean and nothing of the shape): a thin object's direction inside
    one voxel, e.g. a tap's handle bar about one voxel wide, shows in its points' covariance (its principal axis),
    where the mean and the occupancy do not. Offsets u = continuous index - voxel index in [0, 1); cov = E[u u^T] -
    E[u] E[u]^T, scaled by 12 so that points spread uniformly along one axis of the voxel give 1 on that axis.
    """
    points = jnp.asarray(points)
    if mask is None:
        mask = jnp.ones(points.shape[:1], bool)
    dims = grid_dims(D)
    f = _continuous_index(jnp.where(jnp.isfinite(points), points, 0), bounds, dims)
    u = f - jnp.clip(jnp.floor(f), 0, jnp.asarray(dims, f.dtype) - 1)
    i, j = np.triu_indices(3)
    order = [0, 3, 5, 1, 2, 4]  # triu (xx, xy, xz, yy, yz, zz) -> [xx, yy, zz, xy, xz, yz]
    uu = (u[:, i] * u[:, j])[:, order]
    mean, counts = scatter_mean(points, jnp.concatenate([u, uu], -1), mask, bounds, dims)
    m1, m2 = mean[..., :3], mean[..., 3:]
    cov = m2 - (m1[..., i] * m1[..., j])[..., order]
    return jnp.where((counts > 1)[..., None], 12.0 * cov, 0.0)


def feature_volume(points: jax.Array, feats: jax.Array, mask: jax.Array | None, bounds, D) -> jax.Array:
    """(Dx, Dy, Dz, C) scatter-mean of per-point features feats (N, C); 0 in empty voxels (see :func:`scatter_mean`)."""
    return scatter_mean(points, feats, mask, bounds, D)[0]


def _trilinear(volume: jax.Array, f: jax.Array, padding_mode: str) -> jax.Array:
    """volume (Dx, Dy, Dz, C); f (N, 3) continuous voxel-centre coordinates (voxel centre idx -> idx)."""
    if padding_mode not in ("zeros", "border"):
        raise ValueError(f"padding_mode must be 'zeros' or 'border', got {padding_mode!r}")
    dims = volume.shape[:3]
    c = volume.shape[3]
    flat = volume.reshape(-1, c)
    hi = jnp.asarray(dims, f.dtype) - 1
    if padding_mode == "border":
        f = jnp.clip(f, 0, hi)
    else:
        # Beyond one voxel outside every corner is out of range and the result is 0 anyway; clipping keeps
        # the int cast safe for huge coordinates (and its zero gradient there is the true gradient).
        f = jnp.clip(f, -2.0, hi + 2.0)
    f0 = jnp.floor(jax.lax.stop_gradient(f))
    w1 = f - f0  # differentiable w.r.t. the points
    w0 = 1.0 - w1
    i0 = f0.astype(jnp.int32)
    out = jnp.zeros((f.shape[0], c), jnp.result_type(volume.dtype, f.dtype))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ix, iy, iz = i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz
                ok = (ix >= 0) & (ix < dims[0]) & (iy >= 0) & (iy < dims[1]) & (iz >= 0) & (iz < dims[2])
                w = (w1[:, 0] if dx else w0[:, 0]) * (w1[:, 1] if dy else w0[:, 1]) * (w1[:, 2] if dz else w0[:, 2])
                w = jnp.where(ok, w, 0)
                lin = (jnp.clip(ix, 0, dims[0] - 1) * dims[1] + jnp.clip(iy, 0, dims[1] - 1)) * dims[2] + jnp.clip(
                    iz, 0, dims[2] - 1
                )
                out = out + w[:, None] * flat[lin]
    return out


def _check_volume(volume):
    volume = jnp.asarray(volume)
    if volume.ndim != 4:
        raise ValueError(f"volume must have shape (Dx, Dy, Dz, C), got {tuple(volume.shape)}")
    return volume


def trilinear_sample(volume: jax.Array, points: jax.Array, bounds, *, padding_mode: str = "zeros") -> jax.Array:
    """Trilinear interpolation of a channels-last grid at world points (grid_sample, align_corners=False).

    volume: (Dx, Dy, Dz, C) over ``bounds`` (2, 3); points: (N, 3) (or (..., 3)) world metres.
    Returns (..., C) in the promoted float dtype. Zero padding outside (default) or 'border'. Eight gathers of
    contiguous C-vectors plus a weighted sum; differentiable w.r.t. the volume (scatter-add) and the points
    (piecewise linear; the gradient is that of the active cell).
    """
    volume = _check_volume(volume)
    points = jnp.asarray(points)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    lead = points.shape[:-1]
    dims = volume.shape[:3]
    f = _continuous_index(points.reshape(-1, 3), bounds, dims) - 0.5
    return _trilinear(volume, f, padding_mode).reshape(lead + (volume.shape[3],))


def trilinear_sample_normalized(volume: jax.Array, coords: jax.Array, *, padding_mode: str = "zeros") -> jax.Array:
    """As :func:`trilinear_sample` with coords (..., 3) in [-1, 1] (``world_to_normalized``): coords[..., a]
    runs along volume axis a (x, y, z); NB torch's grid_sample lists the last grid axis as (W, H, D), i.e. reversed.
    -1 / +1 are the outer faces of the edge voxels (align_corners=False): index = ((g + 1) D - 1) / 2."""
    volume = _check_volume(volume)
    coords = jnp.asarray(coords)
    if coords.shape[-1] != 3:
        raise ValueError(f"coords must have shape (..., 3), got {tuple(coords.shape)}")
    lead = coords.shape[:-1]
    dtype = _fdtype(coords)
    dims = jnp.asarray(volume.shape[:3], dtype)
    f = ((coords.reshape(-1, 3).astype(dtype) + 1.0) * dims - 1.0) / 2.0
    return _trilinear(volume, f, padding_mode).reshape(lead + (volume.shape[3],))


def patchify_mean(volume: jax.Array, p: int) -> jax.Array:
    """Non-overlapping p^3 average pooling: (..., Dx, Dy, Dz, C) -> (..., Dx/p, Dy/p, Dz/p, C).

    Raises ValueError if some D is not divisible by p (e.g. D=100, p=5 -> 20^3 tokens, as the paper's 8000).
    """
    volume = jnp.asarray(volume)
    if volume.ndim < 4:
        raise ValueError(f"volume must have shape (..., Dx, Dy, Dz, C), got {tuple(volume.shape)}")
    if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or p <= 0:
        raise ValueError(f"patch size p must be a positive int, got {p!r}")
    p = int(p)
    *lead, dx, dy, dz, c = volume.shape
    bad = [d for d in (dx, dy, dz) if d % p]
    if bad:
        raise ValueError(f"volume spatial shape {(dx, dy, dz)} is not divisible by patch size {p}")
    v = volume.reshape(tuple(lead) + (dx // p, p, dy // p, p, dz // p, p, c))
    n = len(lead)
    return jnp.mean(v, axis=(n + 1, n + 3, n + 5))


def _adaptive_matrix(size_in: int, size_out: int) -> np.ndarray:
    """(out, in) averaging matrix of PyTorch's AdaptiveAvgPool: bin i = [floor(i*In/Out), ceil((i+1)*In/Out))."""
    a = np.zeros((size_out, size_in), np.float64)
    for i in range(size_out):
        s = (i * size_in) // size_out
        e = -((-(i + 1) * size_in) // size_out)
        a[i, s:e] = 1.0 / (e - s)
    return a


def adaptive_avg_pool3d(volume: jax.Array, out) -> jax.Array:
    """PyTorch ``AdaptiveAvgPool3d`` on a channels-last grid: (..., Dx, Dy, Dz, C) -> (..., ox, oy, oz, C).

    out: int or 3-tuple. Output cell i along an axis of size In averages input cells
    [floor(i In / Out), ceil((i + 1) In / Out)), so bins overlap when the ratio is not an integer (100 -> 7).
    Computed as three small averaging-matrix contractions at HIGHEST precision (no TF32 on GPU).
    """
    volume = jnp.asarray(volume)
    if volume.ndim < 4:
        raise ValueError(f"volume must have shape (..., Dx, Dy, Dz, C), got {tuple(volume.shape)}")
    outs = grid_dims(out)
    dx, dy, dz = volume.shape[-4:-1]
    dtype = _fdtype(volume)
    ax, ay, az = (jnp.asarray(_adaptive_matrix(i, o), dtype) for i, o in zip((dx, dy, dz), outs))
    v = volume.astype(dtype)
    v = jnp.einsum("ox,...xyzc->...oyzc", ax, v, precision=_HI)
    v = jnp.einsum("oy,...xyzc->...xozc", ay, v, precision=_HI)
    v = jnp.einsum("oz,...xyzc->...xyoc", az, v, precision=_HI)
    return v
