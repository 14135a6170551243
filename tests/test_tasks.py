"""The paper's six tasks (envs/tasks): registry, scenes, success checks, negative tests and scripted experts.

CPU budget: every physics test of a task reads one batched rollout of ``ROWS`` scenes, computed once per module:
  rows 0..5   the task's expert on its own variation (variations spread: i % num_variations)
  row  6      the expert of another variation (the wrong jar / meat / tap; for phone_on_base, its own)
  row  7      the expert with the release replaced by a hold (the object stays grasped in the target region);
              for turn_tap (a joint condition) another random sequence
  rows 8..9   random keyframe sequences (uniform poses in SCENE_BOUNDS, random gripper)
Physics runs in MJX for the grill scene (``MJX_SCENES``: its ``execute``, in chunks of 4 scenes, is the tiny
preset's collection and evaluation program, compiled by conftest anyway; both tasks of the scene share it) and on CPU MuJoCo
(``envs.cpu_reference``: the same controller, no compile) for the other scenes. Compiling ``execute`` for every
scene cost ~1 minute each on CI's two cores; the experts' success in MJX over 100 episodes per task is measured by
``experiments.expert_success`` (results/expert_success.md). Resets, experts and success checks are the MJX-side
functions in every case (CPU states go through ``mjx.put_data``). ``step`` is traced with ``jax.eval_shape``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import cameras, cpu_reference, rollout, tasks
from envs.tasks.base import TaskEnv
from envs.tasks.expert import random_keyframes
from envs.tasks.layout import COLOUR_NAMES, COLOUR_RGB, SPAWN_HALF
from envs.world import ControlAction, KeyframeAction
from _task_checks import assert_keyframes_well_formed, assert_scene_model

N_EXPERT = 6
ROW_WRONG, ROW_HOLD = 6, 7
ROWS = 10
RANDOM_KFS = 4  # random keyframes per random row (the rest of the K slots repeat the last one)
MJX_SCENES = ("grill",)  # scenes whose rollouts run in MJX; the others run on CPU MuJoCo (module docstring)
MJX_BATCH = 4  # the tiny preset's MJX batch (its collections and evaluation): the compiled physics is shared


# ---------------------------------------------------------------------------------------------- registry
def test_registry_names_and_scenes():
    six = ("close_jar", "open_jar", "meat_off_grill", "meat_on_grill", "turn_tap", "phone_on_base")
    assert tasks.VIEWSHIFT_TASKS == six
    assert tasks.ALL_TASKS == six + ("open_drawer", "water_plants", "put_money_in_safe", "take_money_out_safe",
                                     "place_wine_at_rack_location", "stack_blocks")
    assert len(tasks.TASK_SCENES) == 9  # the paper's nine scenes
    assert sorted(sum(tasks.TASK_SCENES.values(), ())) == sorted(tasks.ALL_TASKS)
    # pretraining: one task per scene; open_jar, meat_on_grill and take_money_out_safe stay unseen (paper App. B)
    assert len(tasks.PRETRAIN_TASKS) == 9 and {tasks.scene_of(t) for t in tasks.PRETRAIN_TASKS} == set(tasks.TASK_SCENES)
    assert not {"open_jar", "meat_on_grill", "take_money_out_safe"} & set(tasks.PRETRAIN_TASKS)
    for n in tasks.ALL_TASKS:
        assert tasks.task_class(n).name == n and tasks.task_class(n).scene_name == tasks.scene_of(n)
    assert "pick_block" not in tasks.ALL_TASKS
    with pytest.raises(KeyError) as e:
        tasks.load("close_jars")
    for n in tasks.ALL_TASKS:
        assert n in str(e.value)
    import envs

    assert envs.ALL_TASKS == tasks.ALL_TASKS and envs.VIEWSHIFT_TASKS == six
    with pytest.raises(KeyError):
        envs.load("nope")


def test_registry_caches_instances_and_pick_block_loads():
    a = tasks.load("turn_tap")
    assert tasks.load("turn_tap") is a
    pb = tasks.load("pick_block")
    assert pb.name == "pick_block" and pb.num_expert_keyframes == 3


def test_instructions_and_variations():
    counts = dict(close_jar=20, open_jar=20, meat_off_grill=2, meat_on_grill=2, turn_tap=2, phone_on_base=1,
                  open_drawer=3, water_plants=1, put_money_in_safe=3, take_money_out_safe=3,
                  place_wine_at_rack_location=1, stack_blocks=60)
    for n, v in counts.items():
        cls = tasks.task_class(n)
        assert cls.num_variations == v
        assert len(set(cls.instructions_of())) == v
    jar = tasks.load("close_jar")
    assert jar.instruction(0) == "close the red jar"
    assert tasks.load("open_jar").instruction(19) == "open the white jar"
    assert tasks.load("meat_off_grill").instruction(1) == "take the steak off the grill"
    assert tasks.load("meat_on_grill").instruction(0) == "put the chicken on the grill"
    assert tasks.load("turn_tap").instruction(0) == "turn left tap"
    assert tasks.load("phone_on_base").instruction(0) == "put the phone on the base"
    with pytest.raises(ValueError, match="20"):
        jar.instruction(20)
    words = tasks.all_instructions()  # the vocabulary's sentences: every variation of the twelve tasks, distinct
    assert len(words) == sum(counts.values()) == 118 and len(set(words)) == 118
    assert COLOUR_NAMES[:4] == ("red", "maroon", "lime", "green") and len(COLOUR_RGB) == 20


@pytest.mark.parametrize("scene_name", [s for s in tasks.TASK_SCENES if s in ("jars", "grill", "tap", "phone")])
def test_scene_models(scene_name):
    """Tasks of a scene share the MJCF; every colliding pair is in MJX-JAX's table; meshes stay small."""
    names = tasks.TASK_SCENES[scene_name]
    envs_ = [tasks.load(n) for n in names]
    xml = [e.scene_xml() for e in envs_]
    assert all(x == xml[0] for x in xml)
    m = envs_[0].mj_model
    pairs = assert_scene_model(m)


# ---------------------------------------------------------------------------------------------- rollouts
def _random_keyframes(key, K: int) -> KeyframeAction:
    return random_keyframes(key, RANDOM_KFS, K)


def _hold_keyframes(k: KeyframeAction, K: int) -> KeyframeAction:
    """The expert with its release (the first open after a close) replaced by staying closed at that pose."""
    op = np.asarray(k.gripper_open)
    rel = int(np.nonzero(op[1:] & ~op[:-1])[0][0]) + 1  # first keyframe that opens again
    idx = np.minimum(np.arange(K), rel)
    return KeyframeAction.create(k.pos[idx], k.quat[idx], np.where(np.arange(K) >= rel, False, op[idx]),
                                 k.ignore_collisions[idx])


_RESULTS: dict = {}
_EXEC: dict = {}


def _rollout(name: str) -> dict:
    """One batched rollout of ROWS scenes of task ``name`` (see the module docstring); cached."""
    if name in _RESULTS:
        return _RESULTS[name]
    env = tasks.load(name)
    scene_env = tasks.load(tasks.TASK_SCENES[tasks.scene_of(name)][0])
    V, K = env.num_variations, env.num_expert_keyframes
    rows = np.arange(ROWS)
    var = np.where(rows < N_EXPERT, rows % V, rows % V).astype(np.int32)
    keys = jax.random.split(jax.random.key(tasks.VIEWSHIFT_TASKS.index(name) + 1), ROWS)
    s0 = rollout.compiled(env, "reset")(keys, jnp.asarray(var))
    exp_var = var.copy()
    if V > 1:
        exp_var[ROW_WRONG] = (var[ROW_WRONG] + 1) % V
    kfs = jax.jit(jax.vmap(env.expert_keyframes))(s0, jnp.asarray(exp_var))
    assert kfs.pos.shape == (ROWS, K, 3)
    expert_np = jax.tree.map(np.asarray, kfs)
    rnd = jax.jit(jax.vmap(lambda k: _random_keyframes(k, K)))(jax.random.split(jax.random.key(99 + len(name)), ROWS))
    region_task = name != "turn_tap"
    hold = _hold_keyframes(jax.tree.map(lambda a: a[ROW_HOLD], kfs), K) if region_task else None

    def pick(r):
        if r >= ROW_HOLD + 1 or (r == ROW_HOLD and not region_task):
            return jax.tree.map(lambda a: a[r], rnd)
        if r == ROW_HOLD:
            return hold
        return jax.tree.map(lambda a: a[r], kfs)

    run = jax.tree.map(lambda *a: jnp.stack(a), *[pick(r) for r in rows])
    if tasks.scene_of(name) in MJX_SCENES:
        ex = rollout.compiled(scene_env, "execute")  # shared by both tasks of the scene
        parts, trajs = [], []
        for lo in range(0, ROWS, MJX_BATCH):  # chunks of MJX_BATCH rows, the last one padded with its last row
            rows_c = np.minimum(np.arange(lo, lo + MJX_BATCH), ROWS - 1)
            s = jax.tree.map(lambda a: a[rows_c], s0)
            for k in range(K):
                s, dense = ex(s, jax.tree.map(lambda a: a[rows_c, k], run))
            n = min(MJX_BATCH, ROWS - lo)
            parts.append(jax.tree.map(lambda a: a[:n], s))
            trajs.append(np.asarray(dense.qpos)[:n])
        s = jax.tree.map(lambda *a: jnp.concatenate(a), *parts)
        traj = np.concatenate(trajs)
    else:  # CPU MuJoCo, one scene at a time; the final states stacked back into a batch
        one = lambda tree, r: jax.tree.map(lambda a: a[r], tree)  # noqa: E731
        finals = [cpu_reference.run_keyframes(env, one(s0, r), one(run, r), hold_s=0.0) for r in rows]
        s = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *finals)
        traj = np.asarray(s.data.qpos)
    succ = rollout.compiled(env, "success")
    region = jax.jit(jax.vmap(env.in_target_region))
    out = dict(
        env=env, scene_env=scene_env, s0=s0, s1=s, var=var, expert=expert_np,
        success=np.asarray(succ(s)), region=np.asarray(region(s)),
        success0=np.asarray(succ(s0)), region0=np.asarray(region(s0)),
        finite=bool(np.all(np.isfinite(np.asarray(s.data.qpos))) and np.all(np.isfinite(traj))),
    )
    _RESULTS[name] = out
    return out


@pytest.mark.parametrize("name", tasks.VIEWSHIFT_TASKS)
def test_expert_succeeds(name):
    r = _rollout(name)
    assert r["finite"]
    n_ok = int(r["success"][:N_EXPERT].sum())
    # the issue's >= 90 % on a batch of 6 admits no failure (the experts succeed 100/100, results/expert_success.md)
    assert n_ok == N_EXPERT, f"{name}: expert succeeded in {n_ok}/{N_EXPERT}: {r['success'][:N_EXPERT]}"


@pytest.mark.parametrize("name", tasks.VIEWSHIFT_TASKS)
def test_success_false_at_reset(name):
    r = _rollout(name)
    assert not r["success0"].any() and not r["region0"].any()
    env = r["env"]
    V = env.num_variations
    reset, succ = rollout.compiled(env, "reset"), rollout.compiled(env, "success")
    for start in range(0, max(V, ROWS), ROWS):  # every variation (the reset and success of the rollout, reused)
        v = jnp.arange(start, start + ROWS) % V
        s = reset(jax.random.split(jax.random.key(5 + start), ROWS), v)
        assert not np.asarray(succ(s)).any()


@pytest.mark.parametrize("name", [n for n in tasks.VIEWSHIFT_TASKS if tasks.task_class(n).num_variations > 1])
def test_wrong_target_expert_fails(name):
    r = _rollout(name)
    assert not r["success"][ROW_WRONG] and not r["region"][ROW_WRONG]


@pytest.mark.parametrize("name", [n for n in tasks.VIEWSHIFT_TASKS if n != "turn_tap"])
def test_not_success_while_grasped_in_region(name):
    r = _rollout(name)
    assert r["region"][ROW_HOLD], f"{name}: the held object should be inside the target region"
    assert not r["success"][ROW_HOLD]


def test_random_keyframes_rarely_succeed():
    n = ok = 0
    for name in tasks.VIEWSHIFT_TASKS:
        r = _rollout(name)
        rows = [ROW_HOLD + 1, ROW_HOLD + 2] + ([ROW_HOLD] if name == "turn_tap" else [])
        ok += int(r["success"][rows].sum())
        n += len(rows)
    assert ok <= max(1, math.floor(0.05 * n)), f"random keyframes succeeded in {ok}/{n} episodes"


@pytest.mark.parametrize("name", tasks.VIEWSHIFT_TASKS)
def test_expert_keyframes_well_formed(name):
    """Inside SCENE_BOUNDS, unit quaternions with w >= 0, every move >= 2 cm or >= 10 deg (a repeated pose only
    with a gripper change), and the expected static length K."""
    r = _rollout(name)
    k = r["expert"]
    g = assert_keyframes_well_formed(k)


def test_turn_tap_expert_turns_one_way():
    """The turn keyframe is the grasp yaw + 110 deg on every row, whatever the handle's yaw: a direction chosen from
    the world yaw would give the same view under the policy's yaw augmentation turns of both signs."""
    from gem3d_jax.geometry.quaternion import quat_yaw

    r = _rollout("turn_tap")
    yaw = np.asarray(quat_yaw(jnp.asarray(r["expert"].quat)))[:N_EXPERT]  # (rows, K)
    grasp, turned = yaw[:, 1], yaw[:, 2]
    assert (grasp > 0).any() and (grasp < 0).any(), f"the rows should hold handle yaws of both signs: {grasp}"
    delta = np.rad2deg(np.angle(np.exp(1j * (turned - grasp))))
    np.testing.assert_allclose(delta, 110.0, atol=0.5)
    np.testing.assert_allclose(yaw[:, 3:], np.broadcast_to(turned[:, None], yaw[:, 3:].shape), atol=1e-5)  # release and retreat keep the turned yaw


# ---------------------------------------------------------------------------------------------- smoke
@pytest.mark.parametrize("name", tasks.VIEWSHIFT_TASKS)
def test_smoke_shapes_step_render_colours(name):
    r = _rollout(name)
    env = r["env"]
    s0 = jax.tree.map(lambda a: a[0], r["s0"])
    assert s0.data.qpos.shape == (env.mj_model.nq,) and s0.variation.dtype == jnp.int32
    act = ControlAction(pos=jnp.zeros(3), quat=jnp.array([0.0, 1, 0, 0]), finger=jnp.ones(()))
    out = jax.eval_shape(env.step, s0, act)
    assert jax.tree.structure(out) == jax.tree.structure(s0)
    rgba = np.asarray(jax.vmap(env.geom_rgba)(r["s0"]))
    assert rgba.shape == (ROWS, env.mj_model.ngeom, 4) and np.all((rgba >= 0) & (rgba <= 1))
    if name in ("close_jar", "open_jar"):  # the target jar wears the variation's colour
        t = np.asarray(r["s0"].info["target"])
        jar_rgb = rgba[np.arange(ROWS), env.jar_vis[t], :3]
        assert np.allclose(jar_rgb, COLOUR_RGB[r["var"]])
        other = rgba[np.arange(ROWS), env.jar_vis[1 - t], :3]
        assert not np.any(np.all(np.isclose(other, jar_rgb), -1))
    rig = cameras.front_rig(16, 16)
    # the scene's first task renders the states of both tasks of the scene (same model, one compile)
    obs = rollout.compiled(r["scene_env"], "render", height=16, width=16)(r["s1"], rig)
    assert obs.rgb.shape == (ROWS, 1, 16, 16, 3) and obs.depth.shape == (ROWS, 1, 16, 16)
    assert np.all(np.isfinite(np.asarray(obs.rgb))) and np.asarray(obs.depth).max() > 0


def test_bad_variation_and_layout_bounds():
    env = tasks.load("phone_on_base")
    with pytest.raises(ValueError):
        env.instruction(1)
    for name in tasks.VIEWSHIFT_TASKS:
        r = _rollout(name)
        s0 = r["s0"]
        m = r["env"].mj_model
        hand = r["env"].hand_body
        free_bodies = [b for b in range(m.nbody) if m.body_jntadr[b] >= 0 and b != hand
                       and m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE]
        xy = np.asarray(s0.data.xpos[:, free_bodies, :2])
        assert np.all(np.abs(xy) <= SPAWN_HALF + 1e-6), (name, xy)


def test_task_interface_is_abstract_and_pick_and_place_rows():
    """TaskEnv's interface is abstract (a task missing a method cannot be built); the shared pick-and-place helper
    gives the 6 top-down keyframes every pick-and-place expert uses."""

    class Incomplete(TaskEnv):
        name = "incomplete"

        def add_scene(self, b):
            pass

    with pytest.raises(TypeError, match="abstract"):
        Incomplete()
    from envs.tasks.expert import APPROACH_DZ, pick_and_place

    k = pick_and_place(jnp.array([0.05, -0.02]), 0.03, 0.2, jnp.array([-0.1, 0.1]), 0.08, -0.4, lift_z=0.2,
                       transport_yaw=0.2)
    pos, quat = np.asarray(k.pos), np.asarray(k.quat)
    np.testing.assert_allclose(pos[:, 2], [0.03 + APPROACH_DZ, 0.03, 0.2, 0.2, 0.08, 0.2], atol=1e-6)
    np.testing.assert_allclose(pos[:3, :2], [[0.05, -0.02]] * 3, atol=1e-6)
    np.testing.assert_allclose(pos[3:, :2], [[-0.1, 0.1]] * 3, atol=1e-6)
    assert np.asarray(k.gripper_open).tolist() == [True, False, False, False, True, True]
    assert np.asarray(k.ignore_collisions).tolist() == [False, True, False, False, True, False]
    np.testing.assert_allclose(quat[3], quat[0], atol=1e-6)  # transport keeps the grasp yaw here
    np.testing.assert_allclose(quat[4], quat[5], atol=1e-6)
    assert not np.allclose(quat[4], quat[0])
    down = np.array([0.0, 0.0, -1.0])
    for q in quat:  # top-down: the TCP's z axis points at the table
        w, x, y, z = q
        np.testing.assert_allclose([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], down, atol=1e-6)
