"""The plants scene's task ``water_plants`` (envs/tasks/plants.py): instructions, scene model, success at reset,
and CPU MuJoCo episodes (no MJX ``execute`` compile): the expert pours and succeeds, a can left tilted, a pour
beside the pot and random keyframes do not. The episodes run once per module (``_episodes``)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import cpu_reference, rollout, tasks
from envs.tasks import plants
from envs.tasks.expert import random_keyframes
from envs.world import KeyframeAction
from _task_checks import assert_keyframes_well_formed, assert_scene_model

NAME = "water_plants"
EXPERT_SEEDS = (0, 1, 2)  # rows of the batch
POUR_KF = 4  # index of the expert's pour keyframe


def _env():
    return tasks.load(NAME)


def _kf_subset(k: KeyframeAction, idx) -> KeyframeAction:
    """Keyframes ``k`` (numpy leaves) reordered by ``idx`` (host side: no eager JAX ops)."""
    return jax.tree.map(lambda a: a[np.asarray(idx)], k)


B = 8  # one batch size for every compiled function (reset, expert keyframes, success, region)


def _row(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def _is_key(a) -> bool:
    return jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key)


def _host(tree):
    """Every leaf as numpy (PRNG keys stay JAX arrays): rows of it are cut without a compile per leaf."""
    return jax.tree.map(lambda a: a if _is_key(a) else np.asarray(a), tree)


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a) if _is_key(a[0]) else np.stack([np.asarray(x) for x in a]), *trees)


@functools.lru_cache(maxsize=None)
def _episodes() -> dict:
    """Resets of B scenes (MJX); CPU episodes: rows 0..2 the expert, row 3 the can left tilted (every keyframe
    after the pour repeats it), row 4 the pour 9 cm beside the pot, row 5 random keyframes; rows 6, 7 unused."""
    env = _env()
    K = env.num_expert_keyframes
    s0 = rollout.compiled(env, "reset")(jax.random.split(jax.random.key(3), B), jnp.zeros(B, jnp.int32))
    kfs = jax.tree.map(np.asarray, jax.jit(jax.vmap(env.expert_keyframes))(s0))
    s0h = _host(s0)
    runs = [_row(kfs, i) for i in EXPERT_SEEDS]
    runs.append(_kf_subset(_row(kfs, 3), np.minimum(np.arange(K), POUR_KF)))
    side = np.zeros((K, 3), np.float32)
    side[3:6, :2] = 0.09 * np.array([np.cos(0.3), np.sin(0.3)])
    k4 = _row(kfs, 4)
    runs.append(k4.replace(pos=k4.pos + side))
    runs.append(jax.tree.map(np.asarray, jax.jit(random_keyframes, static_argnums=(1, 2))(jax.random.key(12), 5, K)))
    finals = [cpu_reference.run_keyframes(env, _row(s0h, i), k) for i, k in enumerate(runs)]
    finals += [finals[0]] * (B - len(finals))
    s1 = _stack(finals)
    success = rollout.compiled(env, "success")
    region = jax.jit(jax.vmap(env.in_target_region))
    return dict(
        env=env, s0=s0, s1=s1, kfs=kfs,
        success0=np.asarray(success(s0)), region0=np.asarray(region(s0)),
        poured0=np.asarray(jax.jit(jax.vmap(env.poured))(s0)),
        success=np.asarray(success(s1)), region=np.asarray(region(s1)),
        poured=np.asarray(s1.info["poured"]), upright=np.asarray(jax.jit(jax.vmap(env.upright))(s1)),
    )


def test_instructions():
    cls = tasks.task_class(NAME)
    assert cls is plants.WaterPlants and cls.num_variations == 1 and cls.instructions_of() == ["water plant"]
    env = _env()
    assert env.instruction(0) == "water plant" and env.scene_name == "plants"
    with pytest.raises(ValueError):
        env.instruction(1)


def test_scene_model():
    env = _env()
    m = env.mj_model
    pairs = assert_scene_model(m)
    assert env.scene_xml() == plants.WaterPlants().scene_xml()  # the scene's one task: a deterministic MJCF
    names = {tuple(sorted(m.geom(g).name for g in p)) for p in pairs}
    assert ("can_handle", "table_top") not in names and ("can_spout", "palm") not in names


def test_false_at_reset():
    r = _episodes()
    env, s = r["env"], r["s0"]
    assert not r["success0"].any() and not r["region0"].any()
    assert not r["poured0"].any() and not np.asarray(s.info["poured"]).any()
    xy = np.asarray(s.data.xpos[:, env.can_body, :2])
    assert np.all(np.abs(xy) <= 0.2 + 1e-6)
    pot = np.asarray(s.data.xpos[:, env.pot_body, :2])
    assert np.all(np.linalg.norm(xy - pot, axis=-1) >= 0.22 - 1e-4)


def test_expert_succeeds_cpu():
    r = _episodes()
    n = len(EXPERT_SEEDS)
    assert r["success"][:n].all() and r["poured"][:n].all() and r["upright"][:n].all()


def test_can_left_tilted_is_not_success():
    r = _episodes()
    assert r["poured"][3] and not r["upright"][3]
    assert not r["success"][3] and not r["region"][3]


def test_pour_beside_the_pot_is_not_success():
    r = _episodes()
    assert not r["poured"][4] and not r["success"][4]


def test_random_keyframes_do_not_succeed():
    assert not _episodes()["success"][5]


def test_expert_keyframes_well_formed():
    r = _episodes()
    k = jax.tree.map(np.asarray, r["kfs"])
    assert k.pos.shape == (B, r["env"].num_expert_keyframes, 3)
    assert_keyframes_well_formed(k)
    # the pour keyframe: tilted by 60 deg from the top-down grasp (a non-top-down orientation)
    tilt = 2 * np.arccos(np.clip(np.abs(np.sum(k.quat[:, POUR_KF] * k.quat[:, POUR_KF - 1], -1)), 0, 1))
    assert np.all(np.abs(np.rad2deg(tilt) - 60) < 0.05)


def test_after_keyframe_ors_the_pour_into_info():
    """``after_keyframe`` (what ``execute`` applies after every keyframe) keeps a pour once seen."""
    r = _episodes()
    env = r["env"]
    s0 = _row(_host(r["s0"]), 0)
    assert not bool(env.after_keyframe(s0).info["poured"])
    s1 = s0.replace(info={**s0.info, "poured": jnp.ones((), bool)})
    assert bool(env.after_keyframe(s1).info["poured"]) and bool(env.in_target_region(s1))  # upright, pour recorded
