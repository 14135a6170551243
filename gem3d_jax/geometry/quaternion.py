"""Quaternions and rotations (pure jnp): the one place the project's rotation maths is written.

Convention: quaternions are (w, x, y, z) (MuJoCo's order), Hamilton product, active rotations: ``quat_to_mat(q) @ v``
rotates v; ``quat_multiply(q1, q2)`` is "q2 first, then q1" (R(q1) R(q2)). q and -q are the same rotation; actions
and labels use the representative with w >= 0 (``quat_canonical``). Everything broadcasts over leading axes and
keeps float64 inputs float64 (float32 otherwise). Angles are radians unless an argument says ``degrees``.

Euler angles follow PerAct's rotation labels: scipy ``Rotation.from_quat(xyzw).as_euler('xyz')``, i.e. *extrinsic*
rotations about the fixed world x, then y, then z axes: R = Rz(c) Ry(b) Rx(a), angles (a, b, c), with a, c in
(-pi, pi] and b in [-pi/2, pi/2]. At gimbal lock (|b| = pi/2) the third angle c is set to 0, as scipy does.

Yaw is a rotation about the world z axis (counter-clockwise seen from above). A *top-down* orientation has its z
axis along world -z (a gripper pointing at the table); its yaw is the heading of its x axis in the table plane.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = [
    "quat_normalize",
    "quat_canonical",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_mat",
    "mat_to_quat",
    "quat_rotate",
    "quat_slerp",
    "axis_angle_quat",
    "quat_angle_between",
    "euler_xyz_to_quat",
    "quat_to_euler_xyz",
    "yaw_matrix",
    "yaw_quat",
    "quat_yaw",
    "top_down_quat",
]

_EPS = 1e-12
# A top-down orientation at yaw 0: a half turn about x, so that the frame's z axis points along world -z.
_DOWN = (0.0, 1.0, 0.0, 0.0)


def _f(x):
    x = jnp.asarray(x)
    return x.astype(jnp.result_type(x.dtype, jnp.float32))


def _check_last(x, n, name):
    if x.shape[-1:] != (n,):
        raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")


def quat_normalize(q: jax.Array) -> jax.Array:
    """(..., 4) -> unit quaternions (..., 4); a (near-)zero quaternion becomes the identity (1, 0, 0, 0), not NaN."""
    q = _f(q)
    _check_last(q, 4, "q")
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    ok = n2 > _EPS
    qn = q * jax.lax.rsqrt(jnp.where(ok, n2, 1.0))
    ident = jnp.zeros_like(q).at[..., 0].set(1.0)
    return jnp.where(ok, qn, ident)


def quat_canonical(q: jax.Array) -> jax.Array:
    """(..., 4) -> the same rotation with w >= 0 (q and -q are the same rotation)."""
    q = _f(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: jax.Array) -> jax.Array:
    """(..., 4) -> (w, -x, -y, -z), the inverse rotation of a unit quaternion."""
    q = _f(q)
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_multiply(q1: jax.Array, q2: jax.Array) -> jax.Array:
    """Hamilton product q1 * q2 (..., 4): the rotation q2 followed by q1."""
    q1, q2 = _f(q1), _f(q2)
    _check_last(q1, 4, "q1")
    _check_last(q2, 4, "q2")
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(..., 4) wxyz -> (..., 3, 3) rotation matrices (the quaternion is normalised first; zero -> identity)."""
    q = quat_normalize(q)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def mat_to_quat(R: jax.Array) -> jax.Array:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0.

    Shepperd's method, branch-free: the four candidate formulas are all evaluated (square roots of clamped
    arguments, so gradients stay finite) and the best-conditioned one (largest diagonal term) is selected.
    """
    R = _f(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t = jnp.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )  # 4w^2, 4x^2, 4y^2, 4z^2
    cands = jnp.stack(
        [
            jnp.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
            jnp.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], -1),
            jnp.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    cands = cands / (2.0 * jnp.sqrt(jnp.maximum(t, 1e-12)))[..., None]
    best = jnp.argmax(t, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotates vectors v (..., 3) by quaternions q (..., 4) (broadcast)."""
    return jnp.einsum("...ij,...j->...i", quat_to_mat(q), _f(v), precision=jax.lax.Precision.HIGHEST)


def quat_slerp(q0: jax.Array, q1: jax.Array, t) -> jax.Array:
    """Spherical linear interpolation along the shorter arc: t = 0 -> q0, t = 1 -> q1 (up to sign).

    q0, q1 (..., 4) unit quaternions, t broadcastable to (...). Returns unit (..., 4) in q0's hemisphere (not
    canonicalised). When the rotations are (almost) equal (sin of the half angle between them < 1e-5) it falls back
    to the normalised lerp. The controller (``envs.world``) moves the gripper's target along this path.
    """
    q0, q1 = _f(q0), _f(q1)
    t = _f(t)[..., None]
    d = jnp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = jnp.where(d < 0, -q1, q1)
    d = jnp.abs(d)
    theta = jnp.arccos(jnp.clip(d, -1.0, 1.0))
    s = jnp.sin(theta)
    small = s < 1e-5
    w0 = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * theta) / jnp.where(small, 1.0, s))
    w1 = jnp.where(small, t, jnp.sin(t * theta) / jnp.where(small, 1.0, s))
    q = w0 * q0 + w1 * q1
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_quat(axis: jax.Array, angle) -> jax.Array:
    """(..., 4) wxyz unit quaternion of a rotation by ``angle`` (rad, (...)) about the unit ``axis`` (..., 3)."""
    axis = _f(axis)
    _check_last(axis, 3, "axis")
    h = 0.5 * jnp.asarray(angle, axis.dtype)
    return jnp.concatenate([jnp.cos(h)[..., None], jnp.sin(h)[..., None] * axis], -1)


def quat_angle_between(q0: jax.Array, q1: jax.Array) -> jax.Array:
    """(...,) rotation angle in [0, pi] (radians) of q0^-1 q1 for unit quaternions q0, q1 (..., 4); sign-invariant."""
    d = jnp.clip(jnp.abs(jnp.sum(_f(q0) * _f(q1), axis=-1)), 0.0, 1.0)
    return 2.0 * jnp.arccos(d)


def _axis_quat(angle, axis: int):
    angle = _f(angle)
    h = 0.5 * angle
    zeros = jnp.zeros_like(h)
    comps = [jnp.cos(h), zeros, zeros, zeros]
    comps[1 + axis] = jnp.sin(h)
    return jnp.stack(comps, axis=-1)


def euler_xyz_to_quat(euler: jax.Array, *, degrees: bool = False) -> jax.Array:
    """(..., 3) extrinsic x-y-z Euler angles (a, b, c) -> (..., 4) unit wxyz with w >= 0.

    Same as scipy ``Rotation.from_euler('xyz', euler, degrees=degrees)`` (R = Rz(c) Ry(b) Rx(a)).
    """
    e = _f(euler)
    _check_last(e, 3, "euler")
    if degrees:
        e = e * (math.pi / 180.0)
    qx, qy, qz = _axis_quat(e[..., 0], 0), _axis_quat(e[..., 1], 1), _axis_quat(e[..., 2], 2)
    return quat_canonical(quat_multiply(qz, quat_multiply(qy, qx)))


def quat_to_euler_xyz(q: jax.Array, *, degrees: bool = False) -> jax.Array:
    """(..., 4) wxyz -> (..., 3) extrinsic x-y-z Euler angles, scipy's ``as_euler('xyz', degrees=degrees)``.

    PerAct's rotation labels are ``quat_to_euler_xyz(q, degrees=True)`` of the w >= 0 quaternion, + 180, binned
    by 5 degrees. Ranges: a, c in (-180, 180], b in [-90, 90] (degrees). Gimbal lock (|b| = 90): c = 0 (scipy).
    """
    R = quat_to_mat(q)
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    r21, r22 = R[..., 2, 1], R[..., 2, 2]
    r01, r11 = R[..., 0, 1], R[..., 1, 1]
    cb = jnp.sqrt(r00 * r00 + r10 * r10)
    b = jnp.arctan2(-r20, cb)
    lock = cb < 1e-6
    a = jnp.where(lock, jnp.arctan2(-r20 * r01, r11), jnp.arctan2(r21, r22))
    c = jnp.where(lock, 0.0, jnp.arctan2(r10, r00))
    e = jnp.stack([a, b, c], axis=-1)
    return e * (180.0 / math.pi) if degrees else e


def yaw_matrix(angle) -> jax.Array:
    """(...,) yaw in radians -> (..., 3, 3) rotation about the world z axis (counter-clockwise seen from above)."""
    a = _f(angle)
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def yaw_quat(angle) -> jax.Array:
    """(...,) yaw in radians -> (..., 4) wxyz quaternion (cos(a/2), 0, 0, sin(a/2)) of the rotation about z
    (not canonicalised)."""
    return _axis_quat(angle, 2)


def quat_yaw(q: jax.Array) -> jax.Array:
    """(..., 4) wxyz -> (...,) yaw (radians, in (-pi, pi]) of the rotated x axis projected on the table plane
    (exact for rotations about z)."""
    q = _f(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def top_down_quat(yaw) -> jax.Array:
    """(...,) yaw (radians) -> (..., 4) wxyz, w >= 0: the top-down orientation (z axis along world -z) whose x axis
    has heading ``yaw`` in the table plane, i.e. yaw_quat(yaw) * (0, 1, 0, 0)."""
    q = quat_multiply(yaw_quat(yaw), jnp.asarray(_DOWN, jnp.float32))
    return quat_canonical(q)
