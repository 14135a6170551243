"""The wine scene's task ``place_wine_at_rack_location`` (envs/tasks/wine.py): instructions, scene model, success
at reset, and CPU MuJoCo episodes (no MJX ``execute`` compile): the expert succeeds, the bottle held in the slot
and random keyframes do not. The episodes run once per module (``_episodes``)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import cpu_reference, rollout, tasks, workspace
from envs.tasks import wine
from envs.tasks.expert import random_keyframes
from _task_checks import assert_keyframes_well_formed, assert_scene_model

NAME = "place_wine_at_rack_location"
EXPERT_ROWS = (0, 1, 2)
ROW_HOLD, ROW_RANDOM = 3, 4
B = 8  # one batch size for every compiled function (reset, expert keyframes, success, region)


def _env():
    return tasks.load(NAME)


def _is_key(a) -> bool:
    return jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key)


def _host(tree):
    """Every leaf as numpy (PRNG keys stay JAX arrays): rows of it are cut without a compile per leaf."""
    return jax.tree.map(lambda a: a if _is_key(a) else np.asarray(a), tree)


def _row(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a) if _is_key(a[0]) else np.stack([np.asarray(x) for x in a]), *trees)


def _hold(k):
    """The expert with its release (the first open after a close) replaced by staying closed at that pose."""
    op = np.asarray(k.gripper_open)
    rel = int(np.nonzero(op[1:] & ~op[:-1])[0][0]) + 1
    idx = np.minimum(np.arange(len(op)), rel)
    k = jax.tree.map(lambda a: a[idx], k)
    return k.replace(gripper_open=np.where(np.arange(len(op)) >= rel, False, k.gripper_open))


@functools.lru_cache(maxsize=None)
def _episodes() -> dict:
    """Resets of B scenes (MJX); CPU episodes: rows 0..2 the expert, row 3 the expert holding the bottle in the
    slot (no release), row 4 random keyframes; rows 5..7 unused."""
    env = _env()
    K = env.num_expert_keyframes
    s0 = rollout.compiled(env, "reset")(jax.random.split(jax.random.key(7), B), jnp.zeros(B, jnp.int32))
    kfs = jax.tree.map(np.asarray, jax.jit(jax.vmap(env.expert_keyframes))(s0))
    s0h = _host(s0)
    runs = [_row(kfs, i) for i in EXPERT_ROWS] + [_hold(_row(kfs, ROW_HOLD))]
    runs.append(jax.tree.map(np.asarray, jax.jit(random_keyframes, static_argnums=(1, 2))(jax.random.key(8), 5, K)))
    finals = [cpu_reference.run_keyframes(env, _row(s0h, i), k) for i, k in enumerate(runs)]
    finals += [finals[0]] * (B - len(finals))
    s1 = _stack(finals)
    success = rollout.compiled(env, "success")
    region = jax.jit(jax.vmap(env.in_target_region))
    return dict(env=env, s0=s0, kfs=kfs, success0=np.asarray(success(s0)), region0=np.asarray(region(s0)),
                success=np.asarray(success(s1)), region=np.asarray(region(s1)))


def test_instructions():
    cls = tasks.task_class(NAME)
    assert cls is wine.PlaceWine and cls.num_variations == 1 and cls.instructions_of() == ["stack wine bottle"]
    env = _env()
    assert env.instruction(0) == "stack wine bottle" and env.scene_name == "wine"
    with pytest.raises(ValueError):
        env.instruction(1)


def test_scene_model():
    env = _env()
    m = env.mj_model
    pairs = assert_scene_model(m)
    assert env.scene_xml() == wine.PlaceWine().scene_xml()  # the scene's one task: a deterministic MJCF
    names = {tuple(sorted(m.geom(g).name for g in p)) for p in pairs}
    assert ("palm", "rack_bar0") not in names and ("bottle", "rack_bar0") in names
    for name in ("rack_bar0", "rack_bar1", "bottle"):  # round bars centre the bottle; no cylinder collides
        assert m.geom(name).type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE


def test_grasp_height_survives_the_oracle_grid():
    """The expert's grasp (TCP 2 mm above the bottle's axis, z = 3 cm) is a voxel centre at D = 32: the oracle's
    snapped grasp is within 1 mm of it (8 mm higher at the old 2.5 cm radius, where the oracle dropped bottles)."""
    from gem3d_jax.policy.agent import OracleAgent

    r = _episodes()
    k = jax.tree.map(np.asarray, OracleAgent(r["env"], workspace.bounds_array(), 32)._quantise(
        jax.tree.map(lambda a: jnp.asarray(a)[None], r["kfs"])))
    assert np.allclose(r["kfs"].pos[:, 1, 2], wine.BOTTLE_R + wine.GRASP_DZ, atol=1e-3)
    assert np.all(np.abs(k.pos[0, :, 1, 2] - r["kfs"].pos[:, 1, 2]) <= 1e-3)


def test_false_at_reset():
    r = _episodes()
    env, s = r["env"], r["s0"]
    assert not r["success0"].any() and not r["region0"].any()
    xy = np.asarray(s.data.xpos[:, env.bottle_body, :2])
    assert np.all(np.abs(xy) <= 0.2 + 1e-6)
    rack = np.asarray(s.data.xpos[:, env.rack_body, :2])
    assert np.all(np.linalg.norm(xy - rack, axis=-1) >= 0.23 - 1e-4)


def test_expert_succeeds_cpu():
    r = _episodes()
    assert r["success"][list(EXPERT_ROWS)].all()


def test_not_success_while_grasped_in_slot():
    r = _episodes()
    assert r["region"][ROW_HOLD] and not r["success"][ROW_HOLD]


def test_random_keyframes_do_not_succeed():
    assert not _episodes()["success"][ROW_RANDOM]


def test_expert_keyframes_well_formed():
    r = _episodes()
    k = jax.tree.map(np.asarray, r["kfs"])
    assert k.pos.shape == (B, r["env"].num_expert_keyframes, 3)
    assert_keyframes_well_formed(k)
