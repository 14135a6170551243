"""The closed-loop evaluator, through the oracle and random agents and the tiny policy."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

import envs
from envs import cameras, workspace
from gem3d_jax import evaluation
from gem3d_jax.errors import ConfigError
from gem3d_jax.policy.agent import Agent, MixedAgent, OracleAgent, RandomAgent

from conftest import POLICY_TASK

B = 4  # the tiny preset's evaluation batch: shares compiled physics with the session fixture


def test_wilson_interval():
    lo, hi = evaluation.wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35
    lo, hi = evaluation.wilson_interval(50, 100)
    assert abs(lo - 0.404) < 2e-3 and abs(hi - 0.596) < 2e-3


def test_closed_loop_observations_are_quantised_as_the_dataset_stores_them():
    """The evaluator feeds the policy frames at the stored resolution (8-bit rgb, 0.1 mm depth steps): the float
    render and the stored frame differ by less than a quantisation step, which moved table points across a voxel
    boundary and flipped a trained policy's gripper."""
    from envs import episodes

    rng = np.random.default_rng(0)
    rgb = rng.uniform(-0.01, 1.01, (2, 8, 8, 3)).astype(np.float32)
    depth = rng.uniform(0.0, 2.0, (2, 8, 8)).astype(np.float32)
    depth[0, 0, 0] = 0.0  # no hit stays no hit
    q_rgb, q_depth = map(np.asarray, evaluation.as_stored(rgb, depth))
    stored_rgb = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)  # envs/collect.py
    np.testing.assert_allclose(q_rgb, stored_rgb.astype(np.float32) / 255.0, atol=1e-6)
    np.testing.assert_allclose(q_depth, episodes.decode_depth(episodes.encode_depth(depth)), atol=1e-7)
    assert q_depth[0, 0, 0] == 0.0 and not np.allclose(q_depth, depth, atol=1e-6)


def test_episode_rigs_are_seeded_shifts():
    rigs, az = evaluation.episode_rigs("large", 6, 16, 16, seed=3)
    rigs2, az2 = evaluation.episode_rigs("large", 6, 16, 16, seed=3)
    assert np.array_equal(az, az2) and np.all((np.abs(az) >= 60) & (np.abs(az) <= 90))
    c2w = np.asarray(rigs.cam2world)[:, 0]
    for a, T in zip(az, c2w):
        assert np.allclose(T, cameras.shifted_front_pose(float(a)), atol=1e-5)
        # the workspace centre projects inside the image
        p = np.linalg.inv(T) @ np.r_[workspace.WORKSPACE_CENTRE, 1.0]
        K = np.asarray(rigs.K)[0, 0]
        uv = (K @ p[:3])[:2] / p[2]
        assert p[2] > 0 and np.all((uv >= 0) & (uv <= 16))


# 16 episodes: with 8, one episode is 12.5 points and a single platform-dependent physics flip (XLA:CPU codegen
# differs between CPUs) failed the 90% bound at D=100; on 16 the oracle keeps 15/16 at D=48 and D=100 (measured)
ORACLE_EPISODES, ORACLE_SEED = 16, 5


@pytest.fixture(scope="module")
def expert_rate(tiny) -> float:
    """The continuous expert's success on the oracle test's episodes (the same keys and variations), once."""
    import jax
    import jax.numpy as jnp

    from envs import rollout

    env = envs.load(POLICY_TASK)
    expert = []
    for s in range(0, ORACLE_EPISODES, B):
        ids = jnp.arange(s, s + B)
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(ORACLE_SEED), i))(ids)
        _, s1, _, _ = rollout.compiled(env, "expert")(keys, (ids % env.num_variations).astype(jnp.int32))
        expert.append(np.asarray(rollout.compiled(env, "success")(s1)))
    return float(np.concatenate(expert).mean())


@pytest.mark.parametrize("D", [32, 48, 100])
def test_oracle_keeps_expert_success(expert_rate, D):
    """The discrete action space (voxel centres at every preset's D, 5-degree bins) can solve the task."""
    env = envs.load(POLICY_TASK)
    r = evaluation.run_episodes(env, OracleAgent(env, workspace.bounds_array(), D), task=POLICY_TASK,
                                instruction_of=env.instruction, num_episodes=ORACLE_EPISODES, height=32, width=32,
                                max_keyframes=env.num_expert_keyframes, batch_size=B, seed=ORACLE_SEED)
    assert expert_rate >= 0.75
    assert r.rate >= 0.9 * expert_rate, (D, r.rate, expert_rate)


def test_random_agent_fails(tiny):
    env = envs.load(POLICY_TASK)
    r = evaluation.run_episodes(env, RandomAgent(workspace.bounds_array(), 32, seed=0), task=POLICY_TASK,
                                instruction_of=env.instruction, num_episodes=8, height=32, width=32,
                                max_keyframes=6, batch_size=B, seed=9)
    assert r.rate <= 0.125


def test_policy_evaluation_is_deterministic(tiny):
    env = envs.load(POLICY_TASK)
    agent = Agent.load(tiny["policy"])
    kw = dict(task=POLICY_TASK, instruction_of=env.instruction, num_episodes=B, shift="moderate", height=32, width=32,
              max_keyframes=3, batch_size=B, seed=11)
    a = evaluation.run_episodes(env, agent, **kw)
    b = evaluation.run_episodes(env, agent, **kw)
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.successes, b.successes)
    assert np.array_equal(a.azimuths, b.azimuths) and np.all(np.abs(a.azimuths) <= 30)
    # a policy trained with another episode length (the proprio's time) is refused before anything runs
    other = copy.copy(agent)
    other.run = dataclasses.replace(agent.run, data=dataclasses.replace(agent.run.data, episode_length=8))
    with pytest.raises(ConfigError, match="episode_length"):
        evaluation.run_episodes(env, other, **kw)


def test_mixed_agent_takes_the_named_parts_from_the_oracle(tiny):
    """MixedAgent (the oracle-parts diagnostic): with the position taken from the oracle the executed keyframes are
    the oracle's positions; with only the rotation taken, the first keyframe's position is the policy's own."""
    env = envs.load(POLICY_TASK)
    policy = Agent.load(tiny["policy"])
    D = policy.cfg.D
    kw = dict(task=POLICY_TASK, instruction_of=env.instruction, num_episodes=B, height=32, width=32, max_keyframes=2,
              batch_size=B, seed=11)
    oracle = evaluation.run_episodes(env, OracleAgent(env, workspace.bounds_array(), D), **kw)
    own = evaluation.run_episodes(env, policy, **kw)
    trans = evaluation.run_episodes(env, MixedAgent(policy, OracleAgent(env, workspace.bounds_array(), D),
                                                    ("trans",)), **kw)
    rot = evaluation.run_episodes(env, MixedAgent(policy, OracleAgent(env, workspace.bounds_array(), D), ("rot",)),
                                  **kw)
    np.testing.assert_allclose(trans.actions, oracle.actions, atol=1e-6)
    np.testing.assert_allclose(rot.actions[:, 0], own.actions[:, 0], atol=1e-6)
    assert not np.allclose(own.actions[:, 0], oracle.actions[:, 0], atol=1e-3)  # the two sources differ
    with pytest.raises(ValueError, match="subset of"):
        MixedAgent(policy, OracleAgent(env, workspace.bounds_array(), D), ("yaw",))
    with pytest.raises(ValueError, match="must match"):
        MixedAgent(policy, OracleAgent(env, workspace.bounds_array(), D + 4), ("rot",))


def test_a_diverged_episode_ends_as_a_failure_and_spares_the_others(tiny, monkeypatch):
    """An action that leaves MJX non-finite ends that episode (failure, reported in ``diverged``, its last finite
    state kept); the other episodes of the batch run on and no NaN reaches the agent."""
    import jax.numpy as jnp

    from envs import rollout

    env = envs.load(POLICY_TASK)
    real = rollout.compiled
    calls = {"n": 0}

    def compiled(env_, name, **kw):
        fn = real(env_, name, **kw)
        if name != "execute":
            return fn

        def execute(s, a):
            s2, info = fn(s, a)
            calls["n"] += 1
            if calls["n"] == 2:  # the second keyframe of episode 0 blows up
                q = s2.data.qpos.at[0, 0].set(jnp.nan)
                s2 = s2.replace(data=s2.data.replace(qpos=q))
            return s2, info

        return execute

    monkeypatch.setattr(rollout, "compiled", compiled)
    seen = []

    class Spy(RandomAgent):
        def act(self, obs, **kw):
            seen.append(np.isfinite(np.asarray(obs["proprio"])).all())
            return super().act(obs, **kw)

    r = evaluation.run_episodes(env, Spy(workspace.bounds_array(), 32, seed=0), task=POLICY_TASK,
                                instruction_of=env.instruction, num_episodes=B, height=32, width=32,
                                max_keyframes=3, batch_size=B, seed=9)
    assert r.diverged.tolist() == [True] + [False] * (B - 1)
    assert not r.successes[0] and all(seen) and len(seen) == 3
