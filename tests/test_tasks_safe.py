"""The safe scene's tasks (envs/tasks/safe.py): instructions, model, success checks, negative tests and experts.

Physics runs on CPU MuJoCo (``envs.cpu_reference.run_keyframes``: no MJX ``execute`` compile); only MJX ``reset``
and the success checks are compiled. Every episode is run once per module (``_episodes``) and shared:
  expert   the task's expert on seeds 0..2 (variations 0, 1, 2: bottom, middle, top)
  wrong    seed 3, variation 0 (bottom), run with the expert of the top shelf
  hold     seed 4, variation 1, the expert with its release replaced by staying closed at that pose
  random   seed 5, random keyframes (uniform poses in SCENE_BOUNDS, random gripper)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import cpu_reference, rollout, scene, tasks
from envs.tasks import safe
from envs.tasks.expert import random_keyframes
from envs.world import KeyframeAction
from _task_checks import assert_keyframes_well_formed, assert_scene_model

NAMES = ("put_money_in_safe", "take_money_out_safe")
N_EXPERT = 3
WRONG_SEED, WRONG_VAR, WRONG_EXPERT = 3, 0, 2
HOLD_SEED, HOLD_VAR = 4, 1
RANDOM_SEED = 5


def _hold_keyframes(k: KeyframeAction) -> KeyframeAction:
    """The expert with its release (the first open after a close) replaced by staying closed at that pose."""
    op = np.asarray(k.gripper_open)
    K = op.shape[0]
    rel = int(np.nonzero(op[1:] & ~op[:-1])[0][0]) + 1
    idx = np.minimum(np.arange(K), rel)
    return KeyframeAction.create(np.asarray(k.pos)[idx], np.asarray(k.quat)[idx],
                                 np.where(np.arange(K) >= rel, False, op[idx]), np.asarray(k.ignore_collisions)[idx])


_CACHE: dict = {}
_CHECKS: dict = {}


def _checks(env):
    """jit(vmap) of (success, in_target_region): one program per task for reset and end states (same shapes)."""
    if env.name not in _CHECKS:
        _CHECKS[env.name] = jax.jit(jax.vmap(lambda s: (env.success(s), env.in_target_region(s))))
    return _CHECKS[env.name]


def _episodes(name: str) -> dict:
    """Every CPU-reference episode of task ``name`` (see the module docstring), run once per module."""
    if name in _CACHE:
        return _CACHE[name]
    env = tasks.load(name)
    K = env.num_expert_keyframes
    # one MJX reset of all the episodes' layouts, one batched expert
    seeds = list(range(N_EXPERT)) + [WRONG_SEED, HOLD_SEED, RANDOM_SEED]
    var = np.array([0, 1, 2, WRONG_VAR, HOLD_VAR, 0], np.int32)
    s0 = rollout.compiled(env, "reset")(jnp.stack([jax.random.key(s) for s in seeds]), jnp.asarray(var))
    exp_var = var.copy()
    exp_var[N_EXPERT] = WRONG_EXPERT
    kfs = jax.tree.map(np.asarray, jax.jit(jax.vmap(env.expert_keyframes))(s0, jnp.asarray(exp_var)))
    s0_np = jax.tree.map(np.asarray, s0.data)  # host copies: slicing them below compiles nothing
    row = lambda tree, i: jax.tree.map(lambda a: a[i], tree)
    plans = [row(kfs, i) for i in range(N_EXPERT + 1)]
    plans.append(_hold_keyframes(row(kfs, N_EXPERT + 1)))
    plans.append(jax.tree.map(np.asarray, jax.jit(random_keyframes, static_argnums=(1, 2))(jax.random.key(77), 5, K)))
    ends = []
    for i, p in enumerate(plans):
        like = s0.replace(data=row(s0_np, i), key=s0.key[i], variation=var[i], info={"target": var[i]},
                          frame=np.zeros((), np.int32))
        ends.append(cpu_reference.run_keyframes(env, like, p))
    data = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *[e.data for e in ends])
    s1 = s0.replace(data=data, frame=np.stack([np.asarray(e.frame) for e in ends]))
    success, region = _checks(env)(s1)
    out = dict(
        env=env, s0=s0, s1=s1, var=var, expert=kfs, success=np.asarray(success), region=np.asarray(region),
        notes=np.asarray(s1.data.xpos[:, env.notes_body]),
        finite=bool(np.all(np.isfinite(np.asarray(s1.data.qpos)))),
    )
    _CACHE[name] = out
    return out


# ---------------------------------------------------------------------------------------------- language and model
def test_instructions_and_variations():
    put, take = (tasks.task_class(n) for n in NAMES)
    assert put.num_variations == take.num_variations == 3
    assert put.instructions_of() == [f"put the money away in the safe on the {s} shelf" for s in
                                     ("bottom", "middle", "top")]
    assert take.instruction_for(0) == "take the money out of the bottom shelf and place it on the table"
    assert take.instruction_for(2) == "take the money out of the top shelf and place it on the table"
    assert len(set(put.instructions_of() + take.instructions_of())) == 6
    assert put.scene_name == take.scene_name == "safe"
    with pytest.raises(ValueError):
        tasks.load("put_money_in_safe").instruction(3)


def test_scene_model():
    """Both tasks build the identical MJCF; every colliding pair is in MJX-JAX's table (<= 24); the safe stays in
    SCENE_BOUNDS below 0.45 m; the notes are thick enough for 2 cm voxels."""
    envs_ = [tasks.load(n) for n in NAMES]
    assert envs_[0].scene_xml() == envs_[1].scene_xml()
    m = envs_[0].mj_model
    pairs = assert_scene_model(m)
    assert safe.ROOF_Z + safe.SLAB <= 0.45 and 2 * safe.NOTES_HALF[2] >= 0.015
    # the compartments fit the gripper holding the notes (palm top 7 cm above the TCP)
    assert safe.ENTRY_DZ + 0.07 < safe.GAP and safe.ENTRY_DZ - 0.01 > 2 * safe.NOTES_HALF[2]
    assert 2 * safe.INNER_HALF_W > 2 * scene.PALM_HALF[1]


def test_success_false_at_reset_and_layout():
    """Neither success nor region at reset, for every variation (one MJX reset batch); the notes start where the
    task says (put: on the table in front of the safe; take: on the named shelf) inside the spawn square."""
    for name in NAMES:
        env = tasks.load(name)
        v = jnp.arange(6) % 3
        s = rollout.compiled(env, "reset")(jax.random.split(jax.random.key(11), 6), v)
        success, region = _checks(env)(s)
        assert not np.asarray(success).any() and not np.asarray(region).any()
        assert np.all(np.asarray(s.info["target"]) == np.asarray(v)) and s.info["target"].dtype == jnp.int32
        p = np.asarray(s.data.xpos[:, env.notes_body])
        assert np.all(np.abs(p[:, :2]) <= 0.2 + 1e-6)
        want_z = safe.NOTES_HALF[2] + (safe.SHELF_Z[np.asarray(v)] if name == "take_money_out_safe" else 0.0)
        np.testing.assert_allclose(p[:, 2], want_z, atol=1e-5)
        # the safe's corners stay inside SCENE_BOUNDS
        c = np.asarray(s.data.xpos[:, env.safe_body, :2])
        yaw = np.asarray(s.data.qpos)[:, env.joint_qpos("safe_yaw")]  # the hinge is the safe's yaw
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = sx * safe.HALF_DEPTH, sy * safe.HALF_WIDTH
                cx = c[:, 0] + lx * np.cos(yaw) - ly * np.sin(yaw)
                cy = c[:, 1] + lx * np.sin(yaw) + ly * np.cos(yaw)
                assert np.all(np.abs(cx) <= 0.32) and np.all(np.abs(cy) <= 0.32)


# ---------------------------------------------------------------------------------------------- CPU-reference episodes
@pytest.mark.parametrize("name", NAMES)
def test_expert_succeeds(name):
    r = _episodes(name)
    assert r["finite"]
    assert r["success"][:N_EXPERT].all(), (name, r["success"][:N_EXPERT], r["notes"][:N_EXPERT])


@pytest.mark.parametrize("name", NAMES)
def test_wrong_shelf_expert_fails(name):
    r = _episodes(name)
    i = N_EXPERT
    assert not r["success"][i] and not r["region"][i]
    z = r["notes"][i, 2]
    if name == "put_money_in_safe":  # placed, but on the top shelf instead of the bottom one
        assert abs(z - (safe.SHELF_Z[WRONG_EXPERT] + safe.NOTES_HALF[2])) < 0.01
    else:  # nothing grasped: the notes still lie on their shelf, where they started
        np.testing.assert_allclose(r["notes"][i], np.asarray(r["s0"].data.xpos[i, r["env"].notes_body]), atol=0.01)


@pytest.mark.parametrize("name", NAMES)
def test_not_success_while_grasped_in_region(name):
    r = _episodes(name)
    i = N_EXPERT + 1
    assert r["region"][i], f"{name}: the held notes should be inside the target region: {r['notes'][i]}"
    assert not r["success"][i]


@pytest.mark.parametrize("name", NAMES)
def test_random_keyframes_do_not_succeed(name):
    r = _episodes(name)
    assert not r["success"][N_EXPERT + 2]


@pytest.mark.parametrize("name", NAMES)
def test_expert_keyframes_well_formed(name):
    """Inside SCENE_BOUNDS, unit quaternions with w >= 0, every move >= 2 cm or >= 10 deg (a repeated pose only
    with a gripper change), and the static length K."""
    r = _episodes(name)
    k = r["expert"]
    assert k.pos.shape == (N_EXPERT + 3, r["env"].num_expert_keyframes, 3)
    g = assert_keyframes_well_formed(k)
