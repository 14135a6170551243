"""PerAct's keyframe rule, on hand-made sequences and on expert trajectories."""

import jax
import numpy as np
import pytest

from envs import collect as collect_lib
from envs import keyframes, rollout
from envs.tasks.pick_block import PickBlock


def test_gripper_change_and_last_frame():
    g = np.array([1, 1, 1, 0, 0, 0, 0, 0], bool)
    v = np.ones((8, 3))  # always moving: no stops
    assert keyframes.discover_keyframes(g, v) == [3, 7]


def test_stopped_with_buffer():
    T = 20
    g = np.ones(T, bool)
    v = np.ones((T, 2))
    v[6:14] = 0.0  # stationary for 8 frames: a stop at 6, the buffer blocks 7..10, another stop at 11
    kf = keyframes.discover_keyframes(g, v)
    assert kf == [6, 11, 19]


def test_adjacent_last_two_are_merged():
    g = np.ones(6, bool)
    v = np.ones((6, 1))
    v[4] = 0.0  # index 4 is second-to-last: never a stop
    assert keyframes.discover_keyframes(g, v) == [5]
    g = np.array([1, 1, 1, 1, 0, 0], bool)  # change at 4, last at 5 -> 4 dropped
    assert keyframes.discover_keyframes(g, np.ones((6, 1))) == [5]


def test_demo_augmentation_chains():
    starts = keyframes.demo_augmentation_starts(35, [12, 25, 34], every=10)
    assert starts == [(0, [12, 25, 34]), (10, [12, 25, 34]), (20, [25, 34]), (30, [34])]


def test_validation():
    with pytest.raises(ValueError, match="8 frames but velocities has 7"):
        keyframes.discover_keyframes(np.ones(8, bool), np.ones((7, 2)))


def test_recovers_expert_waypoints():
    """On expert trajectories (controller output, valid frames only) the rule finds one keyframe per expert
    keyframe action, at the settled frame, where the gripper is at the expert's pose."""
    env = PickBlock()
    B = 16  # test_world.py's batch: the same compiled expert program (JAX's persistent cache shares it)
    keys = jax.random.split(jax.random.key(3), B)
    s0, s1, dense, kfs = rollout.compiled(env, "expert")(keys, np.zeros(B, np.int32))
    tp, tq = jax.vmap(env.tcp_pose)(s0)
    for b in range(B):
        d_np = {f: np.asarray(getattr(dense, f))[b] for f in dense.__dataclass_fields__}
        k_np = {f: np.asarray(getattr(kfs, f))[b] for f in kfs.__dataclass_fields__}
        s0_np = {
            "qpos": np.asarray(s0.data.qpos[b]), "qvel": np.asarray(s0.data.qvel[b]),
            "mocap_pos": np.asarray(s0.data.mocap_pos[b, 0]), "mocap_quat": np.asarray(s0.data.mocap_quat[b, 0]),
            "tcp_pos": np.asarray(tp[b]), "tcp_quat": np.asarray(tq[b]),
            "finger_pos": np.asarray(s0.data.qpos[b, env.finger_qpos]),
        }
        valid = d_np["valid"]
        ep = collect_lib.episode_arrays(env, s0_np, dict(d_np), k_np, True, task="pick_block", variation=0, seed=0)
        # expected: the settled frame of every macro step, in the compacted (reset-frame-first) timeline
        settled = np.cumsum(valid.sum(-1))  # index of each macro's last valid frame (+1 for the reset frame, -1)
        assert ep["keyframes"].tolist() == settled.tolist()
        err = np.linalg.norm(ep["tcp_pos"][ep["keyframes"]] - k_np["pos"], axis=-1)
        assert err.max() < 0.01, err
