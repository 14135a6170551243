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


def test_tolerance_perturbation_turns_yaw_and_moves_in_plane():
    """experiments.tolerance moves every keyframe of an episode by the same error: top-down poses keep pointing down
    with their yaw turned by the episode's signed error, positions move in the table plane, the gripper is kept."""
    import jax.numpy as jnp

    from envs.tasks.expert import keyframes
    from experiments.tolerance import perturb_keyframes
    from gem3d_jax.geometry.quaternion import quat_rotate, quat_yaw

    rows = [((0.1, 0.0, 0.3), 0.2, True, False), ((0.1, 0.0, 0.2), 0.2 + 1.9, False, True)]
    one = keyframes(rows)
    kfs = jax.tree.map(lambda x: jnp.stack([x, x]), one)  # B = 2 episodes, K = 2
    yaw = np.array([np.deg2rad(20.0), -np.deg2rad(35.0)])
    off = np.array([[0.01, -0.02], [0.0, 0.0]])
    p = perturb_keyframes(kfs, yaw, off)
    for b in range(2):
        for k in range(2):
            got = float(quat_yaw(p.quat[b, k])) - float(quat_yaw(kfs.quat[b, k]))
            assert abs((got - yaw[b] + np.pi) % (2 * np.pi) - np.pi) < 1e-5
            down = np.asarray(quat_rotate(p.quat[b, k], jnp.array([0.0, 0.0, 1.0])))
            np.testing.assert_allclose(down, [0, 0, -1], atol=1e-5)  # the TCP's z still points down
    np.testing.assert_allclose(np.asarray(p.pos - kfs.pos)[:, :, :2], np.broadcast_to(off[:, None], (2, 2, 2)),
                               atol=1e-6)
    np.testing.assert_array_equal(np.asarray(p.pos[..., 2]), np.asarray(kfs.pos[..., 2]))
    np.testing.assert_array_equal(np.asarray(p.gripper_open), np.asarray(kfs.gripper_open))
    z = perturb_keyframes(kfs, np.zeros(2), np.zeros((2, 2)))
    np.testing.assert_allclose(np.asarray(z.quat), np.asarray(kfs.quat), atol=1e-6)
