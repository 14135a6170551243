"""EWA projection of 3D Gaussians into pinhole cameras (the maths of gsplat's fully fused projection).

For each (view, Gaussian): the centre goes to camera space (OpenCV axes, ``geometry.camera``), Gaussians with
z outside [near, far] are culled, the 3D covariance R S S^T R^T is pushed through the perspective Jacobian
J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]] where (tx/z, ty/z) is (x/z, y/z) clamped to the image
frustum plus 30 % of the half field of view on each side (gsplat's clamp; the 2D mean uses the unclamped
point), the low-pass ``eps2d`` (0.3 px^2) is added to the diagonal of the 2D covariance, Gaussians with a
non-positive determinant or opacity < 1/255 are culled, and the opacity-aware per-axis extent
k = min(3.33, sqrt(2 ln(255 o))) gives integer pixel radii ceil(k sqrt(Sigma_xx)), ceil(k sqrt(Sigma_yy))
(gsplat >= 1.4). Gaussians whose box lies off the image are culled as well.

Every small matrix product is written as broadcast multiplies and sums rather than ``dot``: f32 dots run in
TF32 on an H100 by default, which would cost about 1e-3 relative error here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gem3d_jax.geometry.quaternion import quat_to_mat
from gem3d_jax.splat.types import ALPHA_THRESHOLD, GAUSSIAN_EXTEND, SH_C0, SH_C1, Gaussians


class Projected(NamedTuple):
    """Per-(view, Gaussian) screen-space quantities of one scene.

    feats: (F=10, V, N) rows mean_x, mean_y (pixels), conic a, b, c (inverse 2D covariance [[a, b], [b, c]],
        1/px^2), opacity (0 where culled), red, green, blue, depth z (metres).
    radius: (2, V, N) float, pixel half-extents (x, y) of the box, 0 where culled (no gradient).
    valid: (V, N) bool, survived every cull.
    """

    feats: jax.Array
    radius: jax.Array
    valid: jax.Array


def _matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Exact-f32 batched product of small matrices (..., m, k) x (..., k, n) without a dot."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def sh_to_rgb(coeffs: jax.Array, dirs: jax.Array) -> jax.Array:
    """(N, K, 3) SH coefficients (K = 1 or 4) and (V, N, 3) unit view directions -> (V, N, 3) RGB >= 0."""
    rgb = SH_C0 * coeffs[None, :, 0, :]
    if coeffs.shape[-2] == 4:
        x, y, z = dirs[..., 0:1], dirs[..., 1:2], dirs[..., 2:3]
        rgb = rgb + SH_C1 * (-y * coeffs[None, :, 1, :] + z * coeffs[None, :, 2, :] - x * coeffs[None, :, 3, :])
    return jnp.maximum(rgb + 0.5, 0.0)


def project(
    gaussians: Gaussians,
    K: jax.Array,
    cam2world: jax.Array,
    height: int,
    width: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
) -> Projected:
    """Projects N Gaussians of one scene into V cameras.

    gaussians: one scene (means (N, 3) world metres, ...; see ``Gaussians``).
    K: (V, 3, 3) intrinsics in pixels; cam2world: (V, 4, 4) OpenCV poses (``gem3d_jax.geometry.Rig``).
    Returns ``Projected`` (feats (10, V, N), radius (2, V, N), valid (V, N)); dtype follows ``means``.
    """
    means = gaussians.means
    dt = means.dtype
    K = K.astype(dt)
    cam2world = cam2world.astype(dt)
    Rc2w = cam2world[:, :3, :3]  # (V, 3, 3) columns = camera axes in the world
    centre = cam2world[:, :3, 3]  # (V, 3)
    W2C = jnp.swapaxes(Rc2w, -1, -2)  # world -> camera rotation
    rel = means[None, :, :] - centre[:, None, :]  # (V, N, 3)
    pc = jnp.sum(W2C[:, None, :, :] * rel[:, :, None, :], axis=-1)  # (V, N, 3) camera coordinates
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    fx, fy = K[:, 0, 0][:, None], K[:, 1, 1][:, None]
    cx, cy = K[:, 0, 2][:, None], K[:, 1, 2][:, None]

    valid = (z >= near_plane) & (z <= far_plane)
    zs = jnp.where(valid, z, 1.0)  # safe denominator: culled entries must not produce NaN gradients
    rz = 1.0 / zs
    mean_x = fx * x * rz + cx
    mean_y = fy * y * rz + cy

    # gsplat persp_proj: clamp x/z, y/z to the frustum plus 0.3 tan(fov/2) before building J.
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = zs * jnp.clip(x * rz, -lim_x_neg, lim_x_pos)
    ty = zs * jnp.clip(y * rz, -lim_y_neg, lim_y_pos)
    zero = jnp.zeros_like(zs)
    J = jnp.stack(
        [jnp.stack([fx * rz, zero, -fx * tx * rz * rz], -1), jnp.stack([zero, fy * rz, -fy * ty * rz * rz], -1)], -2
    )  # (V, N, 2, 3)

    # Sigma2D = J W R S S^T R^T W^T J^T = T T^T with T = J W R S.
    M = quat_to_mat(gaussians.quats.astype(dt)) * gaussians.scales.astype(dt)[:, None, :]  # (N, 3, 3) = R S
    JW = _matmul(J, W2C[:, None, :, :])  # (V, N, 2, 3)
    Tm = _matmul(JW, M[None])  # (V, N, 2, 3)
    a = jnp.sum(Tm[..., 0, :] * Tm[..., 0, :], -1) + eps2d
    b = jnp.sum(Tm[..., 0, :] * Tm[..., 1, :], -1)
    c = jnp.sum(Tm[..., 1, :] * Tm[..., 1, :], -1) + eps2d
    det = a * c - b * b
    valid = valid & (det > 0)
    det_s = jnp.where(valid, det, 1.0)
    conic_a, conic_b, conic_c = c / det_s, -b / det_s, a / det_s

    opac = jnp.broadcast_to(gaussians.opacities.astype(dt)[None, :], z.shape)
    valid = valid & (opac >= ALPHA_THRESHOLD)
    # Opacity-aware extent (gsplat >= 1.4); under it the alpha >= 1/255 ellipse lies inside the box, so
    # the tile-binned renderer and the dense reference compute the same function.
    o_sg = jax.lax.stop_gradient(opac)
    extend = jnp.minimum(GAUSSIAN_EXTEND, jnp.sqrt(2.0 * jnp.log(jnp.maximum(o_sg / ALPHA_THRESHOLD, 1.0))))
    a_sg, c_sg = jax.lax.stop_gradient(a), jax.lax.stop_gradient(c)
    rad_x = jnp.ceil(extend * jnp.sqrt(jnp.maximum(a_sg, 0.0)))
    rad_y = jnp.ceil(extend * jnp.sqrt(jnp.maximum(c_sg, 0.0)))
    valid = valid & ~((rad_x <= radius_clip) & (rad_y <= radius_clip))
    mx_sg, my_sg = jax.lax.stop_gradient(mean_x), jax.lax.stop_gradient(mean_y)
    off = (mx_sg + rad_x <= 0) | (mx_sg - rad_x >= width) | (my_sg + rad_y <= 0) | (my_sg - rad_y >= height)
    valid = valid & ~off

    colors = gaussians.colors.astype(dt)
    if colors.ndim == 2:
        rgb = jnp.broadcast_to(colors[None], z.shape + (3,))
    else:
        d = rel / jnp.sqrt(jnp.sum(rel * rel, axis=-1, keepdims=True))
        rgb = sh_to_rgb(colors, d)

    opac = jnp.where(valid, opac, 0.0)
    feats = jnp.stack(
        [mean_x, mean_y, conic_a, conic_b, conic_c, opac, rgb[..., 0], rgb[..., 1], rgb[..., 2], z], axis=0
    )
    radius = jnp.where(valid[None], jnp.stack([rad_x, rad_y]), 0.0)
    return Projected(feats=feats, radius=radius, valid=valid)
