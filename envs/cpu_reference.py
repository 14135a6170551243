"""The keyframe controller on CPU MuJoCo (``mujoco.mj_step``): a reference for the MJX controller.

Same interpolation, speed bounds and phases as ``TabletopEnv.execute``, in numpy (float64, orientations through
MuJoCo's own quaternion functions), on a ``mujoco.MjData`` of the same model, so tests can check that behaviour
(e.g. friction-only grasps) does not depend on MJX.
"""

from __future__ import annotations

import math

import jax
import mujoco
import numpy as np

from envs import scene as scene_lib
from envs import world


def _rotation_between(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """(3,) rotation vector r (radians, the shorter way round) with q0 * exp(r) = q1 (MuJoCo's ``mju_subQuat``)."""
    r = np.zeros(3)
    mujoco.mju_subQuat(r, np.asarray(q1, np.float64), np.asarray(q0, np.float64))
    return r


def _along(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """The orientation a fraction ``t`` of the way from q0 to q1 along the shorter arc (slerp), wxyz unit."""
    q = np.array(q0, np.float64)
    mujoco.mju_quatIntegrate(q, _rotation_between(q0, q1), float(t))
    return q


def make_data(env, qpos: np.ndarray) -> mujoco.MjData:
    """CPU MjData at a reset qpos from ``env.reset`` (mocap at the hand's pose, fingers open)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.mocap_pos[0] = qpos[env.hand_qpos : env.hand_qpos + 3]
    d.mocap_quat[0] = qpos[env.hand_qpos + 3 : env.hand_qpos + 7]
    d.ctrl[:2] = scene_lib.FINGER_TRAVEL
    mujoco.mj_forward(m, d)
    return d


def step(env, d: mujoco.MjData, pos, quat, finger: float) -> None:
    m = env.mj_model
    n = env.config.substeps
    p0, q0 = d.mocap_pos[0].copy(), d.mocap_quat[0].copy()
    d.ctrl[:2] = float(np.clip(finger, 0, 1)) * scene_lib.FINGER_TRAVEL
    for k in range(n):
        s = (k + 1) / n
        d.mocap_pos[0] = p0 + s * (np.asarray(pos) - p0)
        d.mocap_quat[0] = _along(q0, np.asarray(quat, np.float64), s)
        mujoco.mj_step(m, d)


def execute(env, d: mujoco.MjData, pos, quat, gripper_open: bool) -> None:
    cfg = env.config
    p0, q0 = d.mocap_pos[0].copy(), d.mocap_quat[0].copy()
    p1 = np.asarray(pos, np.float64)
    q1 = np.asarray(quat, np.float64)
    q1 = q1 / np.linalg.norm(q1)
    dist = np.linalg.norm(p1 - p0)
    ang = float(np.linalg.norm(_rotation_between(q0, q1)))
    need = math.ceil(max(dist / cfg.max_lin_speed, ang / cfg.max_ang_speed) / cfg.ctrl_dt - 1e-6)
    n_move = min(need, cfg.max_move_frames)
    n_path = max(need, 1)
    was_open = d.ctrl[0] > 0.5 * scene_lib.FINGER_TRAVEL
    f_new, f_old = (1.0 if gripper_open else 0.0), (1.0 if was_open else 0.0)
    for t in range(cfg.frames_per_keyframe):
        s = min(t + 1, n_move) / n_path
        step(env, d, p0 + s * (p1 - p0), _along(q0, q1, s), f_new if t + 1 > n_move else f_old)


def hold(env, d: mujoco.MjData, frames: int) -> None:
    f = 1.0 if d.ctrl[0] > 0.5 * scene_lib.FINGER_TRAVEL else 0.0
    for _ in range(frames):
        step(env, d, d.mocap_pos[0].copy(), d.mocap_quat[0].copy(), f)


def state_of(env, d: mujoco.MjData, like):
    """The ``envs.world.State`` of a CPU MjData, for the task's (MJX-side) success checks.

    like: the State the CPU episode started from (one scene, e.g. ``env.reset(key, v)``); its key, variation and
    info are kept. The MjData (contacts included) goes through ``mjx.put_data``; ``frame`` counts the control frames
    run on CPU (> 0, so contacts count: ``TabletopEnv.in_contact`` ignores frame 0)."""
    from mujoco import mjx

    data = mjx.put_data(env.mj_model, d, impl="jax")
    frames = max(1, int(round(d.time / env.config.ctrl_dt)))
    return like.replace(data=data, frame=np.asarray(frames, np.int32))


def run_keyframes(env, state0, kfs, hold_s: float = 1.0):
    """Run (K,)-stacked keyframes from a one-scene reset State on CPU MuJoCo, then hold ``hold_s`` seconds;
    returns the final State (``state_of``). The CPU route to a task's success: no MJX compile. A task's
    ``after_keyframe`` record runs after every keyframe, as in ``TabletopEnv.execute``."""
    d = make_data(env, np.asarray(state0.data.qpos, np.float64))
    pos, quat, grip = np.asarray(kfs.pos), np.asarray(kfs.quat), np.asarray(kfs.gripper_open)
    st = state0
    hooked = type(env).after_keyframe is not world.TabletopEnv.after_keyframe
    hook = jax.jit(env.after_keyframe) if hooked else None  # one small compile, not op-by-op dispatch
    for k in range(pos.shape[0]):
        execute(env, d, pos[k], quat[k], bool(grip[k]))
        if hooked:  # the task's record of the settled state, as ``TabletopEnv.execute`` does in MJX
            st = hook(state_of(env, d, st))
    if hold_s > 0:
        hold(env, d, int(round(hold_s / env.config.ctrl_dt)))
    return state_of(env, d, st)
