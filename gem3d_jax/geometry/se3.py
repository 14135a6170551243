"""Rigid transforms and PerAct's SE(3) (yaw + translation) augmentation (pure jnp).

Rotations and quaternions (w, x, y, z) are ``gem3d_jax.geometry.quaternion``'s; this module builds rigid motions
on them. Everything broadcasts over leading axes; angles are radians.

Augmentation (docs/PAPER.md §2.6): a yaw (rotation about the world z axis) through a pivot, then a shift:
p' = Rz(yaw) (p - pivot) + pivot + shift, applied identically to the points and to the action pose.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from gem3d_jax.geometry.quaternion import quat_canonical, quat_multiply, quat_normalize, yaw_matrix, yaw_quat

__all__ = [
    "apply_points",
    "make_transform",
    "invert_transform",
    "apply_transform",
    "rotate_about_pivot",
    "sample_yaw_translation",
    "augment_points",
    "augment_pose",
    "augmentation_matrix",
    "inverse_augmentation",
]


def _f(x):
    x = jnp.asarray(x)
    return x.astype(jnp.result_type(x.dtype, jnp.float32))


def apply_points(R: jax.Array, t: jax.Array, points: jax.Array) -> jax.Array:
    """p -> R p + t for points (..., 3), R (3, 3), t (3,)."""
    R, t, points = _f(R), _f(t), _f(points)
    return jnp.einsum("ij,...j->...i", R, points, precision=jax.lax.Precision.HIGHEST) + t


def make_transform(R: jax.Array, t: jax.Array) -> jax.Array:
    """R (..., 3, 3), t (..., 3) -> (..., 4, 4) homogeneous rigid transform."""
    R, t = _f(R), _f(t)
    top = jnp.concatenate([R, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def invert_transform(T: jax.Array) -> jax.Array:
    """(..., 4, 4) rigid transform -> its inverse [R^T, -R^T t]."""
    T = _f(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return make_transform(Rt, -jnp.einsum("...ij,...j->...i", Rt, t, precision=jax.lax.Precision.HIGHEST))


def apply_transform(T: jax.Array, points: jax.Array) -> jax.Array:
    """Applies one (4, 4) rigid transform to points (..., 3)."""
    T = _f(T)
    return apply_points(T[:3, :3], T[:3, 3], points)


def rotate_about_pivot(points: jax.Array, yaw, pivot: jax.Array) -> jax.Array:
    """Rotates points (..., 3) by ``yaw`` (scalar, radians) about the vertical axis through ``pivot`` (3,)."""
    pivot = _f(pivot)
    return apply_points(yaw_matrix(yaw), jnp.zeros((3,), pivot.dtype), _f(points) - pivot) + pivot


def sample_yaw_translation(
    key: jax.Array,
    bounds,
    trans_frac=0.125,
    max_yaw_deg: float = 45.0,
    yaw_step_deg: float = 5.0,
) -> tuple[jax.Array, jax.Array]:
    """Draws one PerAct SE(3) augmentation (docs/PAPER.md §2.6: ``aug_xyz`` 0.125, ``aug_rpy`` [0, 0, 45] at 5 deg).

    key: ``jax.random`` key; bounds (2, 3); trans_frac: scalar or (3,) fraction of the bounds' extent.
    Returns yaw (scalar, radians): uniform over the multiples of ``yaw_step_deg`` in [-max_yaw_deg, max_yaw_deg]
    (19 values by default, 0 included), and shift (3,) = (max - min) * trans_frac * U(-1, 1) per axis (metres).
    PerAct's retry-until-the-gripper-stays-in-bounds loop is the caller's (it knows the pose).
    """
    if not yaw_step_deg > 0:
        raise ValueError(f"yaw_step_deg must be > 0, got {yaw_step_deg}")
    if not max_yaw_deg >= 0:
        raise ValueError(f"max_yaw_deg must be >= 0, got {max_yaw_deg}")
    nsteps = int(math.floor(max_yaw_deg / yaw_step_deg + 1e-9))
    b = jnp.asarray(bounds)
    if b.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {tuple(b.shape)}")
    b = _f(b)
    # One uniform draw of 4 numbers (cheaper to compile than split + randint + uniform): u[0] picks the yaw step
    # (floor(u (2n+1)) is uniform over the 2n+1 steps), u[1:] the shift.
    u = jax.random.uniform(key, (4,), b.dtype)
    k = jnp.clip(jnp.floor(u[0] * (2 * nsteps + 1)), 0, 2 * nsteps) - nsteps
    yaw = k * (yaw_step_deg * math.pi / 180.0)
    frac = jnp.broadcast_to(jnp.asarray(trans_frac, b.dtype), (3,))
    shift = (b[1] - b[0]) * frac * (2.0 * u[1:] - 1.0)
    return yaw, shift


def augment_points(points: jax.Array, yaw, shift: jax.Array, pivot: jax.Array) -> jax.Array:
    """p' = Rz(yaw) (p - pivot) + pivot + shift for points (..., 3); yaw scalar (radians), shift, pivot (3,)."""
    return rotate_about_pivot(points, yaw, pivot) + _f(shift)


def augment_pose(
    pos: jax.Array, quat: jax.Array, yaw, shift: jax.Array, pivot: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Moves a pose with the points: pos' as :func:`augment_points`, quat' = yaw_quat(yaw) * quat, with w >= 0.

    pos (3,) world metres, quat (4,) wxyz. The pose's relation to the augmented points equals its relation to
    the original ones (the whole scene undergoes one rigid motion). PerAct pivots about the gripper position,
    so there pos' = pos + shift.
    """
    pos2 = augment_points(pos, yaw, shift, pivot)
    q2 = quat_canonical(quat_normalize(quat_multiply(yaw_quat(yaw), quat_normalize(quat))))
    return pos2, q2


def augmentation_matrix(yaw, shift: jax.Array, pivot: jax.Array) -> jax.Array:
    """(4, 4) world transform of the augmentation (to move cameras along: T @ cam2world)."""
    Rz = yaw_matrix(yaw)
    pivot, shift = _f(pivot), _f(shift)
    t = pivot + shift - jnp.einsum("ij,j->i", Rz, pivot, precision=jax.lax.Precision.HIGHEST)
    return make_transform(Rz, t)


def inverse_augmentation(yaw, shift: jax.Array, pivot: jax.Array):
    """Parameters (yaw', shift', pivot') of the inverse augmentation: augment with them to undo (yaw, shift, pivot).

    p = Rz(-yaw) (p' - (pivot + shift)) + (pivot + shift) - shift.
    """
    shift, pivot = _f(shift), _f(pivot)
    return -_f(yaw), -shift, pivot + shift
