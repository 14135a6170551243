"""Checks shared by the task test modules (tests/test_tasks*.py)."""

from __future__ import annotations

import numpy as np

from envs import scene, workspace


def assert_keyframes_well_formed(k) -> np.ndarray:
    """Expert keyframes k ((B, K)-stacked KeyframeAction, numpy) are inside SCENE_BOUNDS, unit quaternions with
    w >= 0, and every move from the home pose on is >= 2 cm or >= 10 deg (a repeated pose only with a gripper change).
    Returns the gripper-open sequence with the home pose's (open) prepended, (B, K + 1)."""
    lo, hi = workspace.bounds_array()
    assert np.all(k.pos >= lo - 1e-6) and np.all(k.pos <= hi + 1e-6)
    assert np.allclose(np.linalg.norm(k.quat, axis=-1), 1, atol=1e-5) and np.all(k.quat[..., 0] >= -1e-7)
    home_p = np.broadcast_to(np.asarray(scene.HOME_POS, np.float32), k.pos[:, :1].shape)
    home_q = np.broadcast_to(np.asarray(scene.DOWN_QUAT, np.float32), k.quat[:, :1].shape)
    p = np.concatenate([home_p, k.pos], 1)
    q = np.concatenate([home_q, k.quat], 1)
    g = np.concatenate([np.ones_like(k.gripper_open[:, :1]), k.gripper_open], 1)
    dist = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(q[:, 1:] * q[:, :-1], -1)), 0, 1))
    moved = (dist >= 0.02) | (ang >= np.deg2rad(10))
    changed = g[:, 1:] != g[:, :-1]
    assert np.all(moved | (changed & (dist < 1e-6) & (ang < 1e-3))), (dist, np.rad2deg(ang), changed)
    return g


def assert_scene_model(m) -> list:
    """A task scene's MuJoCo model obeys the MJX budget: every colliding pair in MJX-JAX's collision table (1 to 24
    pairs), meshes of <= 24 vertices, the tasks' impratio. Returns the colliding pairs."""
    from envs.tasks.base import TaskEnv

    pairs = scene.check_collision_pairs(m)
    assert 0 < len(pairs) <= 24
    assert all(m.mesh_vertnum[i] <= 24 for i in range(m.nmesh))
    assert m.opt.impratio == TaskEnv.impratio
    return pairs
