"""The drawer scene and ``open_drawer`` (envs/tasks/drawer.py): instructions, the scene's collision pairs, success at
reset (MJX reset), and CPU-MuJoCo episodes (``envs.cpu_reference.run_keyframes``, no MJX ``execute`` compile).

The CPU episodes are run once per module (``_episodes``), one row each:
  rows 0..2  the expert on variations 0, 1, 2 (top, middle, bottom)
  row  3     the expert of the middle drawer on a "top drawer" episode (wrong target)
  row  4     the bottom drawer's expert with its release and retreat replaced by staying closed (still holding)
  row  5     random keyframes (uniform poses in SCENE_BOUNDS, random gripper)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import cpu_reference, rollout, scene, tasks, workspace
from envs.tasks import drawer
from envs.tasks.expert import random_keyframes
from envs.world import KeyframeAction
from _task_checks import assert_scene_model

NAME = "open_drawer"
ROW_WRONG, ROW_HOLD, ROW_RANDOM = 3, 4, 5
STATE_VAR = np.array([0, 1, 2, 0, 2, 1], np.int32)  # the episode's variation per row
EXPERT_VAR = np.array([0, 1, 2, 1, 2, 1], np.int32)  # the variation whose expert runs (row 5: unused)

_CACHE: dict = {}


def _env():
    return tasks.load(NAME)


def _hold_keyframes(k: KeyframeAction) -> KeyframeAction:
    """The expert with its release (the first open after a close) and everything after it replaced by staying
    closed at the release pose."""
    op = np.asarray(k.gripper_open)
    rel = int(np.nonzero(op[1:] & ~op[:-1])[0][0]) + 1
    K = op.shape[0]
    idx = np.minimum(np.arange(K), rel)
    return KeyframeAction.create(np.asarray(k.pos)[idx], np.asarray(k.quat)[idx],
                                 np.where(np.arange(K) >= rel, False, op[idx]), np.asarray(k.ignore_collisions)[idx])


def _episodes() -> dict:
    if _CACHE:
        return _CACHE
    env = _env()
    n = len(STATE_VAR)
    keys = jax.random.split(jax.random.key(7), n)
    s0 = rollout.compiled(env, "reset")(keys, jnp.asarray(STATE_VAR))
    kfs = jax.tree.map(np.asarray, jax.jit(jax.vmap(env.expert_keyframes))(s0, jnp.asarray(EXPERT_VAR)))
    rnd = jax.jit(lambda key: random_keyframes(key, 5, env.num_expert_keyframes))(jax.random.key(11))
    rnd = jax.tree.map(np.asarray, rnd)
    take = jax.jit(lambda s, i: jax.tree.map(lambda a: a[i], s))  # one compile for every row's slice
    metrics = jax.jit(lambda s: dict(
        success=env.success(s), region=env.in_target_region(s), q=env.drawer_openings(s),
        grasped=env.is_grasped(s, jnp.asarray(env.bar_geoms)[s.info["target"]])))
    cab = _cabinet_qpos(env)
    rows = []
    for r in range(n):
        st = take(s0, r)
        k = jax.tree.map(lambda a: a[r], kfs)
        if r == ROW_HOLD:
            k = _hold_keyframes(k)
        elif r == ROW_RANDOM:
            k = rnd
        s1 = cpu_reference.run_keyframes(env, st, k)
        row = {a: np.asarray(b) for a, b in metrics(s1).items()}
        row.update(cabinet0=np.asarray(st.data.qpos)[cab], cabinet1=np.asarray(s1.data.qpos)[cab])
        rows.append(row)
    _CACHE.update(env=env, s0=s0, expert=kfs, rows=rows)
    return _CACHE


def _cabinet_qpos(env) -> np.ndarray:
    return np.array([env.joint_qpos(f"cabinet_{j}") for j in ("x", "y", "yaw")])


# ---------------------------------------------------------------------------------------------- no physics
def test_instructions_and_variations():
    cls = tasks.task_class(NAME)
    assert cls is drawer.OpenDrawer and cls.num_variations == 3 and cls.scene_name == "drawer"
    assert cls.instructions_of() == ["open the top drawer", "open the middle drawer", "open the bottom drawer"]
    env = _env()
    assert env.name == NAME and env.instruction(2) == "open the bottom drawer"
    with pytest.raises(ValueError):
        env.instruction(3)


def test_scene_model():
    """Colliding pairs all in MJX-JAX's table (12 here), no meshes beyond 24 vertices, a deterministic MJCF, and
    handle bars the gripper can hold (>= 1.5 cm) at reachable heights inside the spawn square."""
    env = _env()
    m = env.mj_model
    pairs = assert_scene_model(m)
    assert len(pairs) == 12
    assert env.scene_xml() == drawer.OpenDrawer.scene_xml(env)  # tasks of the scene build one MJCF
    assert m.opt.impratio == drawer.OpenDrawer.impratio
    assert min(2 * drawer.BAR_HALF[0], 2 * drawer.BAR_HALF[2]) >= 0.015
    assert max(drawer.HANDLE_Z) < 0.45 and drawer.CAB_H < scene.HOME_POS[2] - 0.02
    # the pads' 8 cm opening clears the bar, and the neighbouring handles, when centred on a bar
    assert 2 * scene.FINGER_TRAVEL > 2 * drawer.BAR_HALF[2] + 0.04
    assert np.min(np.abs(np.diff(drawer.HANDLE_Z))) - drawer.BAR_HALF[2] > scene.FINGER_TRAVEL + 2 * scene.PAD_HALF[1]


def test_success_false_at_reset():
    env = _env()
    v = jnp.arange(len(STATE_VAR)) % 3  # every variation, at the batch size of the CPU episodes' reset
    s = rollout.compiled(env, "reset")(jax.random.split(jax.random.key(3), len(STATE_VAR)), v)
    checks = jax.jit(jax.vmap(lambda st: (env.success(st), env.in_target_region(st), env.drawer_openings(st))))
    succ, region, q = (np.asarray(a) for a in checks(s))
    assert not succ.any() and not region.any()
    assert np.array_equal(np.asarray(s.info["target"]), np.asarray(v)) and s.info["target"].dtype == jnp.int32
    assert np.allclose(q, 0.0)
    # the cabinet's footprint stays inside the spawn square
    cab = np.asarray(s.data.qpos)[:, _cabinet_qpos(env)]
    cx, cy = drawer.CAB_HALF
    for x, y, yaw in cab:
        corners = np.array([[sx * cx, sy * cy] for sx in (-1, 1) for sy in (-1, 1)])
        R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        assert np.all(np.abs(corners @ R.T + [x, y]) <= 0.2 + 1e-6)


# ---------------------------------------------------------------------------------------------- CPU episodes
def test_expert_succeeds_cpu():
    rows = _episodes()["rows"]
    for r in range(3):
        row = rows[r]
        assert row["success"] and row["region"], (r, row["q"])
        assert row["q"][r] >= drawer.OPEN_FRAC * drawer.TRAVEL
        # the pull drags the cabinet by less than 5 mm / 1 deg
        d = row["cabinet1"] - row["cabinet0"]
        assert np.all(np.abs(d[:2]) < 0.005) and abs(d[2]) < np.deg2rad(1.0), d


def test_wrong_target_expert_fails():
    row = _episodes()["rows"][ROW_WRONG]
    assert row["q"][EXPERT_VAR[ROW_WRONG]] >= drawer.OPEN_FRAC * drawer.TRAVEL  # it did open the middle drawer
    assert not row["success"] and not row["region"]


def test_held_handle_counts_as_open():
    """Nothing-grasped is not part of open_drawer's success (the module docstring): a gripper still holding the
    handle of the pulled-out named drawer succeeds."""
    row = _episodes()["rows"][ROW_HOLD]
    assert row["grasped"]
    assert row["region"] and row["success"]


def test_random_keyframes_do_not_succeed():
    row = _episodes()["rows"][ROW_RANDOM]
    assert not row["success"]


def test_expert_keyframes_well_formed():
    """Inside SCENE_BOUNDS, unit quaternions with w >= 0, every move >= 2 cm or >= 10 deg (a repeated pose only
    with a gripper change), K = num_expert_keyframes, and the grasp pose on the named drawer's bar."""
    c = _episodes()
    env, k = c["env"], c["expert"]
    n, K = k.pos.shape[:2]
    assert K == env.num_expert_keyframes == 6
    lo, hi = workspace.bounds_array()
    assert np.all(k.pos >= lo - 1e-6) and np.all(k.pos <= hi + 1e-6)
    assert np.allclose(np.linalg.norm(k.quat, axis=-1), 1, atol=1e-5) and np.all(k.quat[..., 0] >= -1e-7)
    p = np.concatenate([np.broadcast_to(np.asarray(scene.HOME_POS, np.float32), (n, 1, 3)), k.pos], 1)
    q = np.concatenate([np.broadcast_to(np.asarray(scene.DOWN_QUAT, np.float32), (n, 1, 4)), k.quat], 1)
    g = np.concatenate([np.ones((n, 1), bool), k.gripper_open], 1)
    dist = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(q[:, 1:] * q[:, :-1], -1)), 0, 1))
    moved = (dist >= 0.02) | (ang >= np.deg2rad(10))
    changed = g[:, 1:] != g[:, :-1]
    assert np.all(moved | (changed & (dist < 1e-6) & (ang < 1e-3))), (dist, np.rad2deg(ang), changed)
    assert k.gripper_open.tolist()[0] == [True, True, False, False, True, True]
    # the grasp keyframe puts the TCP on the bar of the expert's drawer; the approach axis is horizontal
    bars = np.asarray(c["s0"].data.geom_xpos)[np.arange(n), env.bar_geoms[EXPERT_VAR]]
    np.testing.assert_allclose(k.pos[:, 2], bars, atol=1e-5)
    w, x, y, z = np.moveaxis(k.quat, -1, 0)
    approach_z = 1 - 2 * (x * x + y * y)  # world z of the TCP's z axis
    opening_z = 2 * (y * z + w * x)  # world z of the TCP's y axis
    assert np.allclose(approach_z, 0, atol=1e-5) and np.allclose(opening_z, 1, atol=1e-5)
