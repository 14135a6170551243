"""Tests of the policy's discrete action labels (PerAct style) and of the SE(3) augmentation of points + labels."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs import workspace
from gem3d_jax import geometry as geo
from gem3d_jax.policy import labels as lab
from gem3d_jax.policy.model import PolicyConfig
from gem3d_jax.policy.train_step import augment_batch
from experiments.configs import policy_model

BOUNDS = workspace.bounds_array()
D = 32
VOX = float((BOUNDS[1, 0] - BOUNDS[0, 0]) / D)  # 2 cm

encode = jax.jit(functools.partial(lab.encode_action, bounds=BOUNDS, D=D))
decode = jax.jit(functools.partial(lab.decode_action, bounds=BOUNDS, D=D))


def random_actions(n: int, seed: int, max_pitch_deg: float = 80.0):
    """n positions inside the bounds and quaternions away from gimbal lock (|pitch| <= max_pitch_deg)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(BOUNDS[0] + 1e-4, BOUNDS[1] - 1e-4, size=(n, 3)).astype(np.float32)
    euler = np.stack([rng.uniform(-179, 179, n), rng.uniform(-max_pitch_deg, max_pitch_deg, n),
                      rng.uniform(-179, 179, n)], -1)
    xyzw = Rotation.from_euler("xyz", euler, degrees=True).as_quat()
    quat = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1).astype(np.float32)
    quat[::2] *= -1  # both signs of the same rotation
    grip = rng.integers(0, 2, n).astype(bool)
    coll = rng.integers(0, 2, n).astype(np.float32)
    return pos, quat, grip, coll, euler


def circ_diff_deg(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def test_round_trip_within_quantisation():
    pos, quat, grip, coll, euler = random_actions(256, 0)
    labels = encode(pos, quat, grip, coll)
    assert labels.trans_idx.shape == (256, 3) and labels.trans_idx.dtype == jnp.int32
    assert labels.rot_bins.shape == (256, 3) and int(labels.rot_bins.min()) >= 0 and int(labels.rot_bins.max()) < 72
    p2, q2, g2, c2 = decode(labels)
    # position: the voxel centre, within half a voxel per axis
    assert np.max(np.abs(np.asarray(p2) - pos)) <= 0.5 * VOX + 1e-6
    # rotation: within 2.5 degrees per Euler axis (circular), away from gimbal lock
    e2 = Rotation.from_quat(np.asarray(q2)[:, [1, 2, 3, 0]]).as_euler("xyz", degrees=True)
    assert np.max(circ_diff_deg(e2, euler)) <= 2.5 + 1e-3
    assert np.all(np.asarray(q2)[:, 0] >= 0) and np.allclose(np.linalg.norm(np.asarray(q2), axis=-1), 1, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(g2), grip)
    np.testing.assert_array_equal(np.asarray(c2), coll > 0.5)


def test_rotation_bins_match_peract_with_scipy():
    """PerAct: quat (w >= 0) -> scipy as_euler('xyz', degrees) + 180 -> round(/5) % 72."""
    _, quat, _, _, _ = random_actions(256, 1, max_pitch_deg=89.0)
    q = np.where(quat[:, :1] < 0, -quat, quat)
    e = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("xyz", degrees=True) + 180.0
    want = np.round(e / 5.0).astype(int) % 72
    got = np.asarray(encode(np.zeros((256, 3), np.float32), quat, 0, 0).rot_bins)
    near_edge = np.abs((e / 5.0) % 1.0 - 0.5) < 1e-3  # float32 vs float64 may round either way there
    assert np.all((got == want) | near_edge)


def test_bin_edges_wrap_and_clipping():
    # Euler (180, 0, -180) -> +180 -> 360 / 5 = 72 -> wraps to bin 0; (0, 0, 0) -> bin 36
    q = geo.euler_xyz_to_quat(jnp.asarray([[180.0, 0.0, -180.0], [0.0, 0.0, 0.0]]), degrees=True)
    bins = np.asarray(encode(jnp.zeros((2, 3)), q, 0, 0).rot_bins)
    np.testing.assert_array_equal(bins[1], [36, 36, 36])
    assert bins[0, 0] in (0, 71) and bins[0, 1] == 36
    assert int(lab.rot_bin_distance(jnp.int32(0), jnp.int32(71), 72)) == 1
    assert int(lab.rot_bin_distance(jnp.int32(3), jnp.int32(70), 72)) == 5
    # decode: bins (36, 36, 36) -> identity quaternion; the max face and outside points clip to the border voxel
    _, qid, _, _ = decode(lab.ActionLabels(jnp.zeros(3, jnp.int32), jnp.full(3, 36, jnp.int32), jnp.int32(1),
                                           jnp.int32(0)))
    np.testing.assert_allclose(np.asarray(qid), [1, 0, 0, 0], atol=1e-6)
    idx = np.asarray(encode(jnp.asarray([BOUNDS[1], BOUNDS[0] - 1.0]), jnp.asarray([[1.0, 0, 0, 0]] * 2), 0, 0)
                     .trans_idx)
    np.testing.assert_array_equal(idx, [[D - 1] * 3, [0] * 3])


def test_decode_logits_is_argmax():
    rng = np.random.default_rng(2)
    trans = rng.normal(size=(3, D, D, D)).astype(np.float32)
    trans[0, 4, 5, 6] = trans[1, 31, 0, 2] = trans[2, 0, 0, 0] = 100.0
    out = dict(trans=jnp.asarray(trans), rot=jnp.asarray(rng.normal(size=(3, 3, 72))),
               grip=jnp.asarray([[0.0, 1.0], [1.0, 0.0], [0.0, 1.0]]), coll=jnp.asarray([[1.0, 0.0]] * 3))
    labels = lab.logits_to_labels(out)
    np.testing.assert_array_equal(np.asarray(labels.trans_idx), [[4, 5, 6], [31, 0, 2], [0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(labels.rot_bins), np.argmax(np.asarray(out["rot"]), -1))
    pos, quat, grip, coll = lab.decode_logits(out, BOUNDS)
    np.testing.assert_allclose(np.asarray(pos[0]), BOUNDS[0] + (np.array([4, 5, 6]) + 0.5) * VOX, atol=1e-6)
    assert quat.shape == (3, 4) and grip.tolist() == [True, False, True] and coll.tolist() == [False] * 3


def test_l2_target_round_trip():
    pos, quat, grip, coll, _ = random_actions(16, 3)
    t = lab.encode_l2_target(pos, quat, grip, coll, BOUNDS)
    assert t.shape == (16, 9) and float(jnp.abs(t[:, :3]).max()) <= 1.0
    p2, q2, g2, c2 = lab.decode_l2(t, BOUNDS)
    np.testing.assert_allclose(np.asarray(p2), pos, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(q2) * quat, -1)), 1.0, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(g2), grip)
    np.testing.assert_array_equal(np.asarray(c2), coll > 0.5)


def test_bad_inputs():
    with pytest.raises(ValueError, match="rot_res_deg"):
        lab.encode_action(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), 0, 0, BOUNDS, D, rot_res_deg=7)
    with pytest.raises(ValueError, match="bounds"):
        lab.encode_action(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), 0, 0, BOUNDS.reshape(-1), D)
    with pytest.raises(ValueError, match="D must"):
        lab.decode_action(lab.ActionLabels(*(jnp.zeros(3, jnp.int32),) * 2, 0, 0), BOUNDS, 0)


# ------------------------------------------------------------------------------------------------ SE(3) round trip
CFG = policy_model("test", D=D, patch=4)


def _aug_batch(pos, quat, seed):
    """Points: random cloud; pixel 0 is the target position itself, pixel 1 a point 5 cm above it."""
    rng = np.random.default_rng(seed)
    b = pos.shape[0]
    pts = rng.uniform(BOUNDS[0], BOUNDS[1], size=(b, 8, 8, 3)).astype(np.float32)
    pts[:, 0, 0] = pos
    pts[:, 0, 1] = pos + np.array([0, 0, 0.05], np.float32)
    return dict(points=jnp.asarray(pts), next_points=jnp.asarray(pts[:, ::-1]), action_pos=jnp.asarray(pos),
                action_quat=jnp.asarray(quat), rgb=jnp.zeros((b, 8, 8, 3)))


augment = jax.jit(lambda batch, key: augment_batch(batch, key, CFG, with_next=True))


@jax.jit
def undo(pos, quat, aug):
    """Applies the inverse of each sample's augmentation to a pose."""
    y_i, s_i, pv_i = geo.inverse_augmentation(aug["yaw"], aug["shift"], aug["pivot"])
    return jax.vmap(geo.augment_pose)(pos, quat, y_i, s_i, pv_i)


def test_labels_survive_se3_augmentation_round_trip():
    pos, quat, grip, coll, _ = random_actions(64, 4)
    pos = 0.6 * pos  # keep targets away from the walls so that most draws succeed
    batch = _aug_batch(pos, quat, 5)
    new, aug = augment(batch, jax.random.key(0))
    ok = np.asarray(aug["ok"])
    assert ok.mean() > 0.9
    yaw, shift = np.asarray(aug["yaw"]), np.asarray(aug["shift"])
    # the draws: yaw a multiple of 5 degrees in [-45, 45], shift within +-12.5% of the bounds, target in bounds
    yd = np.degrees(yaw)
    assert np.all(np.abs(yd) <= 45 + 1e-4) and np.allclose(yd, 5 * np.round(yd / 5), atol=1e-3)
    assert np.all(np.abs(shift) <= 0.125 * (BOUNDS[1] - BOUNDS[0]) + 1e-6)
    assert np.all(np.asarray(geo.in_bounds(new["action_pos"], BOUNDS)))
    assert len(np.unique(np.round(yd[ok]))) > 5  # really random
    # the target moves with the points: pixel 0 (the target) lands on the new target; rigid distances kept
    np.testing.assert_allclose(np.asarray(new["points"][:, 0, 0]), np.asarray(new["action_pos"]), atol=1e-5)
    d_old = np.linalg.norm(np.asarray(batch["points"]) - pos[:, None, None], axis=-1)
    d_new = np.linalg.norm(np.asarray(new["points"]) - np.asarray(new["action_pos"])[:, None, None], axis=-1)
    np.testing.assert_allclose(d_new, d_old, atol=1e-5)
    # o_{t+1}'s points get the same transform
    want_next = jax.vmap(geo.augment_points)(batch["next_points"].reshape(64, -1, 3), aug["yaw"], aug["shift"],
                                             aug["pivot"])
    np.testing.assert_allclose(np.asarray(new["next_points"]).reshape(64, -1, 3), np.asarray(want_next), atol=1e-5)
    # relabel the augmented pose: its voxel is the voxel of the moved target pixel
    labels = encode(new["action_pos"], new["action_quat"], grip, coll)
    idx_pixel0 = np.asarray(geo.voxel_coords(new["points"][:, 0, 0], BOUNDS, D)[0])
    np.testing.assert_array_equal(np.asarray(labels.trans_idx), idx_pixel0)
    # decode and undo the augmentation: the original action within quantisation
    p_a, q_a, g_a, c_a = decode(labels)
    p_b, q_b = undo(p_a, q_a, aug)
    err = np.linalg.norm(np.asarray(p_b) - pos, axis=-1)
    assert np.max(err) <= 0.5 * np.sqrt(3) * VOX + 1e-5  # the voxel centre's error, rotated
    ang = np.degrees(np.asarray(geo.quat_angle_between(q_b, jnp.asarray(quat))))
    assert np.max(ang) <= 2.5 * np.sqrt(3) + 1e-2  # one half bin per Euler axis at most
    np.testing.assert_array_equal(np.asarray(g_a), grip)
    # identity transform -> labels unchanged
    same = encode(jnp.asarray(pos), jnp.asarray(quat), grip, coll)
    ident = np.asarray(aug["yaw"]) == 0
    ident &= np.all(np.asarray(aug["shift"]) == 0, -1)
    np.testing.assert_array_equal(np.asarray(labels.trans_idx)[ident], np.asarray(same.trans_idx)[ident])


def test_augmentation_falls_back_to_identity():
    """A target outside the bounds can never be moved inside by a draw here: every try fails -> identity."""
    pos = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 0.1]], np.float32)
    quat = np.array([[1.0, 0, 0, 0]] * 2, np.float32)
    batch = _aug_batch(pos, quat, 6)
    batch = {k: jnp.concatenate([v] * 32)[:64] for k, v in batch.items()}
    new, aug = augment(batch, jax.random.key(1))
    ok = np.asarray(aug["ok"])
    assert not ok[0::2].any() and ok[1::2].all()
    np.testing.assert_array_equal(np.asarray(new["points"][0::2]), np.asarray(batch["points"][0::2]))
    np.testing.assert_array_equal(np.asarray(new["action_pos"][0::2]), np.asarray(batch["action_pos"][0::2]))
    np.testing.assert_array_equal(np.asarray(new["rgb"]), np.asarray(batch["rgb"]))
