"""The blocks scene's task ``stack_blocks`` (envs/tasks/blocks.py): instructions, the model, success at reset, and
the expert, wrong-target, hold and random episodes on the CPU MuJoCo reference (no MJX ``execute`` compile).

One MJX reset batch covers all 60 variations; the CPU episodes start from rows of it:
  expert rows   variations 0 (stack 2 red), 25 (stack 3 navy), 47 (stack 4 cyan)
  wrong colour  a count-4 scene, the expert of the next colour (it picks the distractors)
  one too few   a count-4 scene, the expert of the same colour with count 3
  hold          a count-3 scene, the expert with its last release replaced by staying closed
  random        random keyframes
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import cpu_reference, rollout, tasks
from envs.tasks import blocks
from envs.tasks.expert import random_keyframes
from envs.world import KeyframeAction
from _task_checks import assert_keyframes_well_formed, assert_scene_model

NAME = "stack_blocks"
EXPERT_VARS = (0, 25, 47)
_CACHE: dict = {}


def _hold(k: KeyframeAction, rel: int) -> KeyframeAction:
    """Keyframes ``k`` (K,) with the release at index ``rel`` replaced by staying closed at that pose."""
    K = k.pos.shape[0]
    idx = np.minimum(np.arange(K), rel)
    op = np.asarray(k.gripper_open)
    return KeyframeAction.create(np.asarray(k.pos)[idx], np.asarray(k.quat)[idx],
                                 np.where(np.arange(K) >= rel, False, op[idx]), np.asarray(k.ignore_collisions)[idx])


def _results() -> dict:
    if _CACHE:
        return _CACHE
    env = tasks.load(NAME)
    V, K = env.num_variations, env.num_expert_keyframes
    var = np.arange(V, dtype=np.int32)
    s0 = rollout.compiled(env, "reset")(jax.random.split(jax.random.key(3), V), jnp.asarray(var))
    # expert keyframes of (state row, expert variation): own experts, wrong colour, one block too few, hold
    rows = list(EXPERT_VARS) + [47, 47, 25]
    exp_var = list(EXPERT_VARS) + [48, 27, 25]
    pick = jax.tree.map(lambda a: a[np.asarray(rows)], s0)
    kfs = jax.jit(jax.vmap(env.expert_keyframes))(pick, jnp.asarray(exp_var, jnp.int32))
    kfs = jax.tree.map(np.asarray, kfs)
    row = lambda t, i: jax.tree.map(lambda a: a[i], t)  # noqa: E731
    runs = [row(kfs, i) for i in range(len(rows) - 1)]
    runs.append(_hold(row(kfs, len(rows) - 1), 6 * 2 + 4))  # count 3: the third block's release
    rnd = jax.jit(random_keyframes, static_argnums=(1, 2))(jax.random.key(11), 5, K)  # jitted: eager is slower
    runs.append(jax.tree.map(np.asarray, rnd))
    rows.append(0)
    succ, region = jax.jit(env.success), jax.jit(env.in_target_region)
    out_s, out_r = [], []
    for r, k in zip(rows, runs):
        s = cpu_reference.run_keyframes(env, row(s0, r), k)
        out_s.append(bool(succ(s)))
        out_r.append(bool(region(s)))
    _CACHE.update(env=env, s0=s0, var=var, kfs=kfs, success=out_s, region=out_r,
                  success0=np.asarray(rollout.compiled(env, "success")(s0)),
                  region0=np.asarray(jax.jit(jax.vmap(env.in_target_region))(s0)))
    return _CACHE


def test_instructions_and_variations():
    cls = tasks.task_class(NAME)
    assert cls.num_variations == 60 and cls.num_expert_keyframes == 24
    words = cls.instructions_of()
    assert len(set(words)) == 60
    assert words[0] == "stack 2 red blocks"
    assert words[19] == "stack 2 white blocks"
    assert words[20] == "stack 3 red blocks"
    assert words[25] == "stack 3 navy blocks"
    assert words[59] == "stack 4 white blocks"
    env = tasks.load(NAME)
    assert env.instruction(47) == "stack 4 cyan blocks"


def test_scene_model():
    env = tasks.load(NAME)
    m = env.mj_model
    pairs = assert_scene_model(m)
    assert len(pairs) == 24
    xml = env.scene_xml()  # the scene's one task: its MJCF is deterministic and is the model's
    assert xml == env.scene_xml()
    m2 = mujoco.MjModel.from_xml_string(xml)
    assert (m2.ngeom, m2.nbody, m2.nq) == (m.ngeom, m.nbody, m.nq)
    # every target block collides with the table, the platform, both pads and the other target blocks
    named = {frozenset((int(a), int(b))) for a, b in pairs}
    table, plat = env.geom_id("table_top"), env.geom_id("platform")
    for i, g in enumerate(env.target_geoms):
        for o in [table, plat, *env.pad_geoms, *[h for h in env.target_geoms if h != g]]:
            assert frozenset((int(g), int(o))) in named, (i, o)
    assert m.opt.impratio == blocks.StackBlocks.impratio


def test_layout_colours_and_success_false_at_reset():
    r = _results()
    env, s0, var = r["env"], r["s0"], r["var"]
    assert not r["success0"].any() and not r["region0"].any()
    ci = np.asarray(s0.info["colour_idx"])
    assert np.all(ci[:, :4] == (var % 20)[:, None])
    assert np.all(ci[:, 4:] != (var % 20)[:, None])
    assert all(len(set(c[4:])) == 4 for c in ci)
    assert np.all(np.asarray(s0.info["count"]) == 2 + var // 20)
    rgba = np.asarray(jax.vmap(env.geom_rgba)(s0))
    np.testing.assert_allclose(rgba[:, env.block_geoms, :3], np.asarray(s0.info["rgb"]))
    xy = np.asarray(s0.data.xpos[:, env.block_bodies, :2])
    assert np.all(np.abs(xy) <= blocks.BLOCK_RANGE + 1e-6)


def test_expert_succeeds_cpu():
    r = _results()
    assert r["success"][:3] == [True, True, True], r["success"]


def test_wrong_colour_and_too_few_blocks_fail():
    r = _results()
    assert not r["success"][3] and not r["region"][3]  # the distractors' colour
    assert not r["success"][4] and not r["region"][4]  # three blocks asked for four


def test_not_success_while_grasped_in_region():
    r = _results()
    assert r["region"][5], "the held third block should complete the tower"
    assert not r["success"][5]


def test_random_keyframes_do_not_succeed():
    assert not _results()["success"][6]


def test_expert_keyframes_well_formed():
    """Inside SCENE_BOUNDS, unit quats with w >= 0, every move >= 2 cm or >= 10 deg (a repeated pose only with a
    gripper change); unused pick-and-place slots hover with the gripper open."""
    r = _results()
    k = r["kfs"]
    assert k.pos.shape == (6, 24, 3)
    g = assert_keyframes_well_formed(k)
    # closes: one per stacked block (count 2, 3, 4), all open in the hover slots
    closes = (g[:, 1:] < g[:, :-1]).sum(1)
    assert closes[:3].tolist() == [2, 3, 4]
    assert np.all(k.gripper_open[0, 12:])
