"""The world: scene building rules, the controller and friction-only grasping (MJX and CPU MuJoCo)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import cpu_reference, rollout, scene
from envs.tasks.pick_block import BLOCK_HALF, PickBlock

B = 16


@pytest.fixture(scope="module")
def env():
    return PickBlock()


_pick = {}


def pick_results(env):
    """Pre-grasp, grasp, lift (the expert), then hold the lift pose for one macro step (2.5 s >= 1 s)."""
    if "r" not in _pick:
        keys = jax.random.split(jax.random.key(0), B)
        s0, s1, dense, kfs = rollout.compiled(env, "expert")(keys, np.zeros(B, np.int32))
        hold = jax.tree.map(lambda x: x[:, -1], kfs)
        assert env.config.frames_per_keyframe * env.config.ctrl_dt >= 1.0
        s2, _ = rollout.compiled(env, "execute")(s1, hold)
        pos, _ = jax.vmap(env.block_pose)(s2)
        _pick["r"] = (s0, dense, pos, jax.vmap(env.success)(s2), s1.data.mocap_pos[:, 0])
    return _pick["r"]


def test_only_the_hand_is_welded(env):
    m = env.mj_model
    assert m.neq == 1
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) for b in (m.eq_obj1id[0], m.eq_obj2id[0])}
    assert names == {"hand", "gripper_target"}
    assert m.nmocap == 1


def test_pick_and_lift_mjx(env):
    s0, dense, pos, succ, _ = pick_results(env)
    z = np.asarray(pos)[:, 2]
    lifted = z > BLOCK_HALF + 0.08
    # 16 of 16 on the Intel CPU machines of 2026-12-14..24, 13 of 16 on an AMD EPYC one (2026-12-24): MJX on XLA:CPU
    # follows another trajectory per CPU (its float reductions are not bitwise portable) and a friction-only grasp
    # is sensitive to it. A grasp that does not work lifts none.
    assert int(lifted.sum()) >= 12, z
    assert int(np.asarray(succ).sum()) >= 12
    assert np.all(np.isfinite(np.asarray(dense.qpos)))


def test_controller_line_speed_and_validity(env):
    s0, dense, _, _, mocap_final = pick_results(env)
    cfg = env.config
    mp = np.asarray(dense.mocap_pos)[0, 0]  # scene 0, first keyframe: (T, 3)
    start = np.asarray(s0.data.mocap_pos)[0, 0]
    path = np.concatenate([start[None], mp])
    step = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    assert step.max() <= cfg.max_lin_speed * cfg.ctrl_dt + 1e-5  # bounded speed
    kf = env.pick_keyframes(jax.tree.map(lambda x: x[0], s0))
    target = np.asarray(kf.pos)[0]
    q0, q1 = np.asarray(s0.data.mocap_quat)[0, 0], np.asarray(kf.quat)[0]
    ang = 2 * np.arccos(min(1.0, abs(float(q0 @ q1))))
    d = target - start
    # straight line: every mocap point lies on the segment start -> target
    t = (mp - start) @ d / (d @ d)
    assert np.allclose(start + t[:, None] * d, mp, atol=1e-5)
    assert np.isclose(t[-1], 1.0, atol=1e-5)  # reached, then held
    valid = np.asarray(dense.valid)[0]  # (K, T)
    duration = max(np.linalg.norm(d) / cfg.max_lin_speed, ang / cfg.max_ang_speed)
    n_move = int(np.ceil(duration / cfg.ctrl_dt - 1e-6))
    assert valid[0].sum() == n_move + 1  # moving frames + the settled frame
    assert valid[0, :n_move].all() and valid[0, n_move + cfg.settle_frames]
    # the grasp keyframe (gripper change) has a single valid settled frame after its (short) move
    g = np.asarray(dense.gripper_open)[0, 1]
    last_valid = np.nonzero(valid[1])[0][-1]
    assert g[0] and not g[last_valid]


def test_pick_and_lift_cpu_mujoco(env):
    """The same model and controller on CPU MuJoCo: friction alone holds the block there too."""
    s0, _, _, _, _ = pick_results(env)
    qpos0 = np.asarray(s0.data.qpos)
    ok = 0
    n = 8
    for b in range(n):
        d = cpu_reference.make_data(env, qpos0[b])
        kfs = env.pick_keyframes(jax.tree.map(lambda x: x[b], s0))
        for k in range(3):
            cpu_reference.execute(env, d, np.asarray(kfs.pos[k]), np.asarray(kfs.quat[k]), bool(kfs.gripper_open[k]))
        cpu_reference.hold(env, d, int(round(1.0 / env.config.ctrl_dt)))
        ok += d.xpos[env.body_id("block")][2] > BLOCK_HALF + 0.08
    assert ok >= n - 1


def test_collision_rule_names_geoms():
    b = scene.SceneBuilder()
    b.add_body('<body name="can" pos="0 0 0.05"><freejoint/>' + scene.geom("can", "cylinder", (0.03, 0.05), mass=0.1) + "</body>")
    with pytest.raises(ValueError, match=r"geom 'palm' \(box.*geom 'can' \(cylinder"):
        b.build()
    b = scene.SceneBuilder()
    b.add_body('<body name="egg" pos="0 0 0.05"><freejoint/>' + scene.geom("egg", "ellipsoid", (0.03, 0.02, 0.02), mass=0.1) + "</body>")
    with pytest.raises(ValueError, match="ellipsoid"):
        b.build()
    # the same shapes as visual-only geoms (or a convex-mesh twin) are fine
    b = scene.SceneBuilder()
    b.add_mesh("can_hull", scene.prism_vertices(0.03, 0.05, 12))
    b.add_body(
        '<body name="can" pos="0 0 0.05"><freejoint/>'
        + scene.visual("can", "cylinder", (0.03, 0.05))
        + scene.collision_twin("can_col", "mesh", None, mesh="can_hull", mass=0.1)
        + "</body>"
    )
    m = b.build()
    assert m.ngeom > 0
