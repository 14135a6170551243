"""gem3d_jax.geometry.quaternion and se3 against scipy's Rotation, plus the augmentation round trips."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from envs import workspace
from gem3d_jax import geometry as G

BOUNDS = workspace.bounds_array()

_q2m = jax.jit(G.quat_to_mat)
_m2q = jax.jit(G.mat_to_quat)
_mul = jax.jit(G.quat_multiply)
_e2q = jax.jit(G.euler_xyz_to_quat, static_argnames="degrees")
_q2e = jax.jit(G.quat_to_euler_xyz, static_argnames="degrees")
_slerp = jax.jit(G.quat_slerp)
_aug_pts = jax.jit(G.augment_points)
_aug_pose = jax.jit(G.augment_pose)
_sample = jax.jit(G.sample_yaw_translation, static_argnums=(2, 3, 4))
_rot = jax.jit(G.quat_rotate)
_conj = jax.jit(G.quat_conjugate)
_angle = jax.jit(G.quat_angle_between)
_yawm = jax.jit(G.yaw_matrix)
_yawq = jax.jit(G.yaw_quat)
_aug_mat = jax.jit(G.augmentation_matrix)
_inv_aug = jax.jit(G.inverse_augmentation)
_pivot = jax.jit(G.rotate_about_pivot)


def _wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()  # xyzw
    q = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def _xyzw(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _same_rot(q1, q2, atol=1e-5):
    d = np.abs(np.sum(np.asarray(q1, np.float64) * np.asarray(q2, np.float64), axis=-1))
    np.testing.assert_allclose(d, 1.0, atol=atol)


R_RAND = Rotation.random(64, random_state=0)


def test_quat_mat_round_trip_against_scipy():
    q = _wxyz(R_RAND).astype(np.float32)
    np.testing.assert_allclose(np.asarray(_q2m(q)), R_RAND.as_matrix(), atol=1e-5)
    q_back = np.asarray(_m2q(R_RAND.as_matrix().astype(np.float32)))
    assert np.all(q_back[:, 0] >= 0)
    np.testing.assert_allclose(q_back, q, atol=1e-5)
    # near-180-degree rotations (w ~ 0): each of the non-w Shepperd branches
    special = Rotation.from_rotvec(np.array([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [2.0, 1.0, -2.5]]) * 0.9999)
    _same_rot(np.asarray(_m2q(special.as_matrix().astype(np.float32))), _wxyz(special))
    # unnormalised input is normalised; the zero quaternion is the identity, not NaN
    np.testing.assert_allclose(np.asarray(_q2m(3.0 * q[:4])), R_RAND.as_matrix()[:4], atol=1e-5)
    np.testing.assert_allclose(np.asarray(_q2m(np.zeros(4, np.float32))), np.eye(3), atol=1e-7)
    # batched leading axes
    assert _q2m(q.reshape(8, 8, 4)).shape == (8, 8, 3, 3)


def test_quat_multiply_conjugate_rotate():
    r1, r2 = R_RAND[:32], R_RAND[32:]
    got = np.asarray(_mul(_wxyz(r1).astype(np.float32), _wxyz(r2).astype(np.float32)))
    _same_rot(got, _wxyz(r1 * r2))  # scipy: r1 * r2 applies r2 first
    v = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(_rot(_wxyz(r1), v)), r1.apply(v), atol=1e-5)
    ident = np.asarray(_mul(_wxyz(r1).astype(np.float32), _conj(_wxyz(r1))))
    _same_rot(ident, np.array([1.0, 0, 0, 0]))
    ang = np.asarray(_angle(_wxyz(r1), _wxyz(r2)))
    np.testing.assert_allclose(ang, (r1.inv() * r2).magnitude(), atol=1e-4)


def test_axis_angle_quat_matches_scipy_rotvec():
    from gem3d_jax.geometry.quaternion import axis_angle_quat

    rng = np.random.default_rng(3)
    axis = rng.normal(size=(16, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-np.pi, np.pi, 16)
    got = np.asarray(axis_angle_quat(axis.astype(np.float32), angle.astype(np.float32)))
    _same_rot(got, _wxyz(Rotation.from_rotvec(axis * angle[:, None])))
    with pytest.raises(ValueError, match="axis"):
        axis_angle_quat(np.ones(2), 0.1)


def test_euler_xyz_matches_scipy_extrinsic():
    q = _wxyz(R_RAND).astype(np.float32)
    ref_deg = R_RAND.as_euler("xyz", degrees=True)
    got_deg = np.asarray(_q2e(q, degrees=True))
    wrap = (got_deg - ref_deg + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(wrap, 0.0, atol=2e-3)
    np.testing.assert_allclose(np.asarray(_q2e(q)), np.deg2rad(got_deg), atol=1e-5)
    e = np.random.default_rng(1).uniform([-180, -89, -180], [180, 89, 180], size=(50, 3)).astype(np.float32)
    _same_rot(np.asarray(_e2q(e, degrees=True)), _wxyz(Rotation.from_euler("xyz", e, degrees=True)))
    _same_rot(np.asarray(_e2q(np.deg2rad(e))), _wxyz(Rotation.from_euler("xyz", e, degrees=True)))
    assert np.all(np.asarray(_e2q(e, degrees=True))[:, 0] >= 0)
    # PerAct's bins (5 degrees) survive the round trip euler -> quat -> euler
    grid = np.array([[-175.0, 35.0, 90.0], [5.0, -60.0, -120.0], [0.0, 0.0, 0.0]], np.float32)
    np.testing.assert_allclose(np.asarray(_q2e(_e2q(grid, degrees=True), degrees=True)), grid, atol=2e-3)


def test_euler_gimbal_lock_follows_scipy():
    e = np.array([[10.0, 90.0, 30.0], [10.0, -90.0, 30.0], [-50.0, 90.0, 0.0]])
    r = Rotation.from_euler("xyz", e, degrees=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = r.as_euler("xyz", degrees=True)
    got = np.asarray(_q2e(_wxyz(r).astype(np.float32), degrees=True))
    np.testing.assert_allclose(got[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(got, ref, atol=0.1)  # f32 near the singularity
    # whatever the angles, they reproduce the rotation
    np.testing.assert_allclose(Rotation.from_euler("xyz", got, degrees=True).as_matrix(), r.as_matrix(), atol=1e-3)


def test_slerp_matches_scipy():
    r0, r1 = R_RAND[:16], R_RAND[16:32]
    t = np.linspace(0, 1, 16).astype(np.float32)
    got = np.asarray(_slerp(_wxyz(r0).astype(np.float32), _wxyz(r1).astype(np.float32), t))
    ref = np.stack([_wxyz(Slerp([0, 1], Rotation.concatenate([r0[i], r1[i]]))(t[i])) for i in range(16)])
    _same_rot(got, ref)
    # endpoints and the near-identical fallback
    q = _wxyz(r0).astype(np.float32)
    _same_rot(np.asarray(_slerp(q, -q, np.full(16, 0.3, np.float32))), q)
    _same_rot(np.asarray(_slerp(q, _wxyz(r1), np.ones(16, np.float32))), _wxyz(r1))


def test_yaw_of_quaternions_and_top_down_orientations():
    a = np.array([0.0, 0.3, -1.2, 3.0, -3.0], np.float32)
    np.testing.assert_allclose(np.asarray(G.quat_yaw(_yawq(a))), a, atol=1e-6)
    td = np.asarray(G.top_down_quat(a))
    assert np.all(td[:, 0] >= 0)
    R = Rotation.from_quat(_xyzw(td))
    np.testing.assert_allclose(R.apply([0.0, 0.0, 1.0]), np.tile([0.0, 0.0, -1.0], (5, 1)), atol=1e-6)  # z down
    x = R.apply([1.0, 0.0, 0.0])  # x axis in the table plane at heading a
    np.testing.assert_allclose(x, np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(G.quat_yaw(td)), a, atol=1e-6)
    np.testing.assert_allclose(np.asarray(G.top_down_quat(0.0)), [0.0, 1.0, 0.0, 0.0], atol=1e-7)


def test_yaw_matrix_and_transforms():
    a = np.array([0.0, 0.3, -1.2, np.pi], np.float32)
    np.testing.assert_allclose(np.asarray(_yawm(a)), Rotation.from_euler("z", a[:, None]).as_matrix(), atol=1e-6)
    _same_rot(np.asarray(_yawq(a)), _wxyz(Rotation.from_euler("z", a[:, None])))
    R = R_RAND[0].as_matrix().astype(np.float32)
    t = np.array([0.1, -0.2, 0.3], np.float32)
    p = np.random.default_rng(2).normal(size=(10, 3)).astype(np.float32)
    T = G.make_transform(R, t)
    np.testing.assert_allclose(np.asarray(G.apply_points(R, t, p)), p @ R.T + t, atol=1e-6)
    np.testing.assert_allclose(np.asarray(G.apply_transform(T, p)), p @ R.T + t, atol=1e-6)
    np.testing.assert_allclose(np.asarray(G.invert_transform(T) @ T), np.eye(4), atol=1e-6)
    pivot = np.array([0.1, 0.2, 0.3], np.float32)
    out = np.asarray(_pivot(np.stack([pivot, pivot + [0, 0, 1.0], pivot + [1.0, 0, 0]]), 0.5, pivot))
    np.testing.assert_allclose(out[:2], [pivot, pivot + [0, 0, 1.0]], atol=1e-6)  # the vertical axis is fixed
    np.testing.assert_allclose(out[2], pivot + [np.cos(0.5), np.sin(0.5), 0], atol=1e-6)


def test_sample_yaw_translation_ranges():
    many = jax.jit(lambda k: jax.vmap(lambda kk: G.sample_yaw_translation(kk, BOUNDS))(jax.random.split(k, 1000)))
    yaw, shift = many(jax.random.key(0))
    deg = np.rad2deg(np.asarray(yaw))
    steps = np.round(deg / 5.0)
    np.testing.assert_allclose(deg, steps * 5.0, atol=1e-4)
    assert set(steps.astype(int).tolist()) == set(range(-9, 10))  # all 19 multiples of 5 in [-45, 45]
    lim = (BOUNDS[1] - BOUNDS[0]) * 0.125
    s = np.asarray(shift)
    assert np.all(np.abs(s) <= lim + 1e-7) and np.all(s.max(0) > 0.9 * lim) and np.all(s.min(0) < -0.9 * lim)
    y0, s0 = _sample(jax.random.key(1), BOUNDS, 0.0, 0.0, 5.0)
    assert float(y0) == 0.0 and float(jnp.abs(s0).max()) == 0.0
    y1, _ = _sample(jax.random.key(1), BOUNDS, (0.1, 0.0, 0.0), 90.0, 45.0)
    assert round(float(np.rad2deg(y1))) in (-90, -45, 0, 45, 90)
    with pytest.raises(ValueError, match="yaw_step_deg"):
        G.sample_yaw_translation(jax.random.key(0), BOUNDS, yaw_step_deg=0.0)


def test_augmentation_moves_pose_with_points_and_inverts():
    rng = np.random.default_rng(3)
    pts = rng.uniform(BOUNDS[0], BOUNDS[1], size=(50, 3)).astype(np.float32)
    pos = np.array([0.05, -0.1, 0.2], np.float32)
    quat = _wxyz(R_RAND[5]).astype(np.float32)
    for seed, pivot in ((0, pos), (1, np.array([-0.5, 0.0, 0.0], np.float32))):  # PerAct's gripper pivot; the base
        yaw, shift = _sample(jax.random.key(seed), BOUNDS, 0.125, 45.0, 5.0)
        pts2 = np.asarray(_aug_pts(pts, yaw, shift, pivot))
        pos2, quat2 = _aug_pose(pos, quat, yaw, shift, pivot)
        pos2, quat2 = np.asarray(pos2), np.asarray(quat2)
        assert quat2[0] >= 0
        # the points seen from the gripper frame are unchanged
        R, R2 = np.asarray(_q2m(quat)), np.asarray(_q2m(quat2))
        np.testing.assert_allclose((pts2 - pos2) @ R2, (pts - pos) @ R, atol=1e-5)
        # rigid: pairwise distances kept; one 4x4 matrix does the same (cameras can move along)
        np.testing.assert_allclose(np.linalg.norm(pts2 - pts2[0], axis=1), np.linalg.norm(pts - pts[0], axis=1),
                                   atol=1e-5)
        T = np.asarray(_aug_mat(yaw, shift, pivot))
        np.testing.assert_allclose(pts @ T[:3, :3].T + T[:3, 3], pts2, atol=1e-5)
        # the inverse augmentation restores both
        iy, ishift, ipiv = _inv_aug(yaw, shift, pivot)
        np.testing.assert_allclose(np.asarray(_aug_pts(pts2, iy, ishift, ipiv)), pts, atol=1e-5)
        pos3, quat3 = _aug_pose(pos2, quat2, iy, ishift, ipiv)
        np.testing.assert_allclose(np.asarray(pos3), pos, atol=1e-5)
        _same_rot(np.asarray(quat3), quat)
    # pivot at the gripper: the position only shifts
    yaw, shift = _sample(jax.random.key(7), BOUNDS, 0.125, 45.0, 5.0)
    np.testing.assert_allclose(np.asarray(_aug_pose(pos, quat, yaw, shift, pos)[0]), pos + np.asarray(shift),
                               atol=1e-6)
