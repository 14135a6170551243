"""The batched tabletop world: state, one control step, and the keyframe controller.

Everything here is written for *one* scene and made batched with ``jax.vmap`` (``TabletopEnv.batched``).
Physics is MJX's pure-JAX backend. Time is counted in control frames of ``ctrl_dt`` (20 Hz by default);
each frame runs ``ctrl_dt / sim_dt`` physics substeps.

Acting (docs/CONTRACTS.md §5): ``step(state, ControlAction)`` sets the mocap target and the finger command for one
control frame. ``execute(state, KeyframeAction)`` is the controller, the only way a policy acts: one
jit-able macro step of a fixed number of frames (``frames_per_keyframe``) that

1. moves the mocap target from its current pose to the keyframe pose along a straight line with a
   slerped orientation, at a bounded linear and angular speed (the slower of the two sets the duration;
   a target farther than the frame budget allows is approached as far as the budget goes),
2. then, if the keyframe's gripper state differs from the current command, switches the finger command
   and waits ``grip_frames`` for the fingers to close or open,
3. waits ``settle_frames`` and holds at the target for the rest of the budget.

The dense trajectory (one entry per frame) carries a validity mask: the moving frames and the single
settled frame at the end of phase 3 are valid; the gripper-actuation and hold frames are not. This makes
PerAct's keyframe rule (gripper change | stopped | last) recover exactly one keyframe per executed
keyframe action from the concatenated valid frames (tests/test_keyframes.py), and keeps long stationary
holds out of the demonstrations. ``gripper_open`` in the dense record is the finger *command*, which
changes at the settled frame.

The ignore-collisions flag is recorded and predicted but has no effect: moves are straight lines and no
planner exists to honour it (README, "Deviations").
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints a note when warp-lang is absent
    from mujoco import mjx

from envs import scene as scene_lib
from gem3d_jax.geometry.quaternion import quat_angle_between, quat_canonical, quat_slerp

# PerAct's keyframe "stopped" threshold is on joint velocities; ours is on the gripper's 8 dofs
# (hand linear m/s, angular rad/s, finger m/s). Moves run at >= 0.3 m/s or >= 1.5 rad/s, so only the
# settled frames fall under it.
STOPPED_VELOCITY = 0.1


def physics_options() -> dict | None:
    """XLA options of an env's compiled programs (envs.rollout's physics and ray-cast renders, and
    ``TabletopEnv.batched``): on a CPU, XLA's defaults stated explicitly (``gem3d_jax.train_utils.CPU_DEFAULT_COMPILE``),
    so that a process-wide fast-compile flag (the test suite sets one: tests/conftest.py) leaves them as every run has
    them: a tiny collection's physics ran 3.5x slower at level 0, and at level 0 its trajectories and a few in 10^5
    of its pixels differ by float rounding (the collected data would then differ from a user's). None on other
    backends. Without such a flag these options change nothing."""
    from gem3d_jax.train_utils import cpu_compile_options

    return cpu_compile_options(fast=False)


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Physics and controller settings shared by every task."""

    sim_dt: float = 0.005  # physics timestep (s)
    ctrl_dt: float = 0.05  # control frame (s): 20 Hz, the rate of dense trajectories on disk
    frames_per_keyframe: int = 50  # fixed macro-step length (2.5 s) of ``execute``
    max_lin_speed: float = 0.3  # m/s of the mocap target
    max_ang_speed: float = 1.5  # rad/s of the mocap target
    grip_frames: int = 8  # frames given to the fingers to open / close
    settle_frames: int = 2  # frames between the end of motion (and gripper) and the settled frame
    episode_length: int = 25  # keyframes per episode at most (PerAct/GEM3D evaluation)

    @property
    def substeps(self) -> int:
        n = self.ctrl_dt / self.sim_dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"ctrl_dt={self.ctrl_dt} must be a positive multiple of sim_dt={self.sim_dt}")
        return int(round(n))

    @property
    def max_move_frames(self) -> int:
        n = self.frames_per_keyframe - self.grip_frames - self.settle_frames - 1
        if n < 1:
            raise ValueError(
                f"frames_per_keyframe={self.frames_per_keyframe} leaves no frame to move in "
                f"(grip_frames={self.grip_frames}, settle_frames={self.settle_frames})"
            )
        return n


@struct.dataclass
class KeyframeAction:
    """A next-best-pose action. pos (3,) TCP position (m); quat (4,) wxyz, w >= 0; gripper_open () bool;
    ignore_collisions () bool (recorded, no effect)."""

    pos: jax.Array
    quat: jax.Array
    gripper_open: jax.Array
    ignore_collisions: jax.Array

    @staticmethod
    def create(pos, quat, gripper_open, ignore_collisions=False) -> "KeyframeAction":
        quat = jnp.asarray(quat, jnp.float32)
        quat = quat_canonical(quat / jnp.linalg.norm(quat, axis=-1, keepdims=True))
        return KeyframeAction(
            pos=jnp.asarray(pos, jnp.float32),
            quat=quat,
            gripper_open=jnp.asarray(gripper_open, bool),
            ignore_collisions=jnp.asarray(ignore_collisions, bool),
        )


@struct.dataclass
class ControlAction:
    """One control frame: mocap target pos (3,), quat (4,) wxyz, finger command () in [0, 1] (1 = open)."""

    pos: jax.Array
    quat: jax.Array
    finger: jax.Array


@struct.dataclass
class State:
    """One scene. ``data``: MJX data; ``key``: the env's PRNG key; ``variation``: () int32;
    ``info``: task-specific arrays of static shape; ``frame``: control frames since reset."""

    data: Any
    key: jax.Array
    variation: jax.Array
    info: dict
    frame: jax.Array


@struct.dataclass
class Dense:
    """Per-frame record of one macro step (T = frames_per_keyframe), or of several concatenated."""

    qpos: jax.Array  # (T, nq)
    qvel: jax.Array  # (T, nv)
    mocap_pos: jax.Array  # (T, 3)
    mocap_quat: jax.Array  # (T, 4)
    tcp_pos: jax.Array  # (T, 3) actual hand (TCP) position
    tcp_quat: jax.Array  # (T, 4)
    finger_pos: jax.Array  # (T, 2) finger joint positions (m)
    gripper_open: jax.Array  # (T,) bool: finger command
    ignore_collisions: jax.Array  # (T,) bool: flag of the action being executed
    valid: jax.Array  # (T,) bool


class TabletopEnv:
    """Base class of the tabletop tasks: the table, the floating gripper and whatever ``build_scene`` adds.

    Subclasses implement ``build_scene(builder)``, ``sample_layout(key, variation) -> (qpos, info)``,
    and (tasks) ``success``, ``expert_keyframes``, ``instruction``. All methods are pure functions of one
    scene's state; use ``jax.vmap`` (or ``self.batched``) for many scenes.
    """

    name = "tabletop"
    num_variations = 1

    def __init__(self, config: WorldConfig | None = None):
        self.config = config or WorldConfig()
        self.config.max_move_frames  # validates
        builder = scene_lib.SceneBuilder(timestep=self.config.sim_dt)
        self.build_scene(builder)
        self.mj_model = builder.build()
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        m = self.mj_model
        self.hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.hand_qpos = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand_free")])
        self.hand_dof = int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand_free")])
        self.finger_qpos = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("finger_left", "finger_right")]
        )
        self.finger_dof = np.array(
            [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("finger_left", "finger_right")]
        )
        self.gripper_dofs = np.concatenate([np.arange(self.hand_dof, self.hand_dof + 6), self.finger_dof])
        self.pad_geoms = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("finger_left_pad", "finger_right_pad")]
        )
        self._renderer = None

    # ---------------------------------------------------------------- to override
    def build_scene(self, builder: scene_lib.SceneBuilder) -> None:
        """Add task bodies to the builder (the table and gripper are always there)."""

    def sample_layout(self, key: jax.Array, variation: jax.Array) -> tuple[jax.Array, dict]:
        """Initial qpos (nq,) with objects placed at random, and task info. Default: the model's qpos0."""
        return jnp.asarray(self.mj_model.qpos0, jnp.float32), {}

    # ---------------------------------------------------------------- ids
    def body_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(f"no body named {name!r} in {self.name}")
        return i

    def geom_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"no geom named {name!r} in {self.name}")
        return i

    def joint_qpos(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise KeyError(f"no joint named {name!r} in {self.name}")
        return int(self.mj_model.jnt_qposadr[i])

    def body_qpos(self, name: str) -> int:
        """qpos address of a body's free joint."""
        b = self.body_id(name)
        j = int(self.mj_model.body_jntadr[b])
        if j < 0 or self.mj_model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise KeyError(f"body {name!r} has no free joint")
        return int(self.mj_model.jnt_qposadr[j])

    # ---------------------------------------------------------------- reset / step
    def reset(self, key: jax.Array, variation: jax.Array | int | None = None) -> State:
        """A new episode. ``variation=None`` draws one uniformly; the env key lives in the state."""
        key, k_var, k_layout = jax.random.split(key, 3)
        if variation is None:
            variation = jax.random.randint(k_var, (), 0, self.num_variations)
        variation = jnp.asarray(variation, jnp.int32)
        qpos, info = self.sample_layout(k_layout, variation)
        home_pos = jnp.asarray(scene_lib.HOME_POS, jnp.float32)
        home_quat = jnp.asarray(scene_lib.DOWN_QUAT, jnp.float32)
        qpos = qpos.at[self.hand_qpos : self.hand_qpos + 3].set(home_pos)
        qpos = qpos.at[self.hand_qpos + 3 : self.hand_qpos + 7].set(home_quat)
        qpos = qpos.at[self.finger_qpos].set(scene_lib.FINGER_TRAVEL)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(
            qpos=qpos,
            mocap_pos=home_pos[None],
            mocap_quat=home_quat[None],
            ctrl=jnp.full((self.mj_model.nu,), scene_lib.FINGER_TRAVEL, jnp.float32).at[2:].set(0.0),
        )
        # Kinematics only (geom poses for rendering and success checks): a full mjx.forward would compile the
        # collision pipeline and solver a second time (~30 s on a 2-core CPU). Contacts are therefore unknown
        # until the first control frame; ``in_contact`` reports none at frame 0 (the gripper starts at its home
        # pose, clear of every object, so nothing is grasped then).
        data = mjx.kinematics(self.mjx_model, data)
        return State(data=data, key=key, variation=variation, info=info, frame=jnp.zeros((), jnp.int32))

    def step(self, state: State, action: ControlAction) -> State:
        """One control frame: move the mocap target to ``action``'s pose and set the finger command.

        The target moves linearly (slerp for orientation) over the frame's ``substeps`` physics steps rather than
        jumping once per frame, so the welded hand moves smoothly and its velocity is the commanded one (a jump
        would make it dash and rest within every frame, and PerAct's "stopped" rule would fire mid-move).
        """
        n = self.config.substeps
        finger = jnp.clip(action.finger, 0.0, 1.0) * scene_lib.FINGER_TRAVEL
        ctrl = state.data.ctrl.at[0].set(finger).at[1].set(finger)
        p0, q0 = state.data.mocap_pos[0], state.data.mocap_quat[0]
        data = state.data.replace(ctrl=ctrl)

        def body(d, k):
            s = (k + 1).astype(jnp.float32) / n
            d = d.replace(
                mocap_pos=(p0 + s * (action.pos - p0))[None], mocap_quat=quat_slerp(q0, action.quat, s)[None]
            )
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(body, data, jnp.arange(n))
        return state.replace(data=data, frame=state.frame + 1)

    # ---------------------------------------------------------------- controller
    def gripper_is_open(self, state: State) -> jax.Array:
        """The finger *command* (bool): open when its target is above half travel."""
        return state.data.ctrl[0] > 0.5 * scene_lib.FINGER_TRAVEL

    def tcp_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Actual TCP (hand body) position (3,) and wxyz quaternion (4,), w >= 0."""
        q = state.data.xquat[self.hand_body]
        return state.data.xpos[self.hand_body], quat_canonical(q)

    def execute(self, state: State, action: KeyframeAction) -> tuple[State, Dense]:
        """Run one keyframe action as a fixed-length macro step (see module docstring)."""
        cfg = self.config
        p0 = state.data.mocap_pos[0]
        q0 = state.data.mocap_quat[0]
        p1 = action.pos.astype(jnp.float32)
        q1 = action.quat.astype(jnp.float32)
        q1 = q1 / jnp.linalg.norm(q1)
        dist = jnp.linalg.norm(p1 - p0)
        ang = quat_angle_between(q0, q1)
        duration = jnp.maximum(dist / cfg.max_lin_speed, ang / cfg.max_ang_speed)
        n_move_needed = jnp.ceil(duration / cfg.ctrl_dt - 1e-6)
        n_move = jnp.minimum(n_move_needed, cfg.max_move_frames).astype(jnp.int32)
        # When the budget is too short, move at full speed and stop short of the target.
        n_path = jnp.maximum(n_move_needed, 1.0)
        was_open = self.gripper_is_open(state)
        want_open = action.gripper_open.astype(bool)
        change = want_open != was_open
        settled = n_move + jnp.where(change, cfg.grip_frames, 0) + cfg.settle_frames
        finger_new = jnp.where(want_open, 1.0, 0.0)
        finger_old = jnp.where(was_open, 1.0, 0.0)

        def frame(st, t):
            t1 = (t + 1).astype(jnp.float32)
            s = jnp.minimum(t1, n_move.astype(jnp.float32)) / n_path
            pos = p0 + s * (p1 - p0)
            quat = quat_slerp(q0, q1, s)
            finger = jnp.where(t + 1 > n_move, finger_new, finger_old)
            st = self.step(st, ControlAction(pos=pos, quat=quat, finger=finger))
            d = st.data
            tp, tq = self.tcp_pose(st)
            rec = Dense(
                qpos=d.qpos,
                qvel=d.qvel,
                mocap_pos=d.mocap_pos[0],
                mocap_quat=d.mocap_quat[0],
                tcp_pos=tp,
                tcp_quat=tq,
                finger_pos=d.qpos[self.finger_qpos],
                gripper_open=jnp.where(t >= settled, want_open, was_open),
                ignore_collisions=action.ignore_collisions.astype(bool),
                valid=(t < n_move) | (t == settled),
            )
            return st, rec

        state, dense = jax.lax.scan(frame, state, jnp.arange(cfg.frames_per_keyframe))
        return self.after_keyframe(state), dense

    def after_keyframe(self, state: State) -> State:
        """Called on the settled state at the end of every ``execute`` (and by the CPU reference after every keyframe):
        where a task records what happened during the episode in ``state.info`` (e.g. water_plants: whether the can
        poured). Default: the state unchanged."""
        return state

    def hold(self, state: State, frames: int) -> State:
        """Keep the current mocap target and finger command for ``frames`` control frames."""
        act = ControlAction(
            pos=state.data.mocap_pos[0],
            quat=state.data.mocap_quat[0],
            finger=jnp.where(self.gripper_is_open(state), 1.0, 0.0),
        )
        state, _ = jax.lax.scan(lambda s, _: (self.step(s, act), None), state, None, length=frames)
        return state

    # ---------------------------------------------------------------- observations
    def proprio(self, state: State, keyframe_index: jax.Array) -> jax.Array:
        """(4,) PerAct's low-dim state: [gripper_open, finger_l, finger_r, time], time in [-1, 1]
        decreasing with the keyframe index (PerAct: (1 - t / (episode_length - 1)) * 2 - 1)."""
        L = self.config.episode_length
        time = (1.0 - keyframe_index / (L - 1)) * 2.0 - 1.0
        f = jnp.clip(state.data.qpos[self.finger_qpos], 0.0, scene_lib.FINGER_TRAVEL)
        return jnp.concatenate([self.gripper_is_open(state).astype(jnp.float32)[None], f, jnp.asarray(time)[None]])

    def in_contact(self, state: State, geom_a: int | np.ndarray, geom_b: int | np.ndarray, tol: float = 1e-3) -> jax.Array:
        """True where any geom of ``geom_a`` touches any geom of ``geom_b`` (contact distance <= tol)."""
        c = state.data._impl.contact
        ga = jnp.atleast_1d(jnp.asarray(geom_a))
        gb = jnp.atleast_1d(jnp.asarray(geom_b))
        g1, g2 = c.geom1, c.geom2
        in_a1 = jnp.any(g1[:, None] == ga[None], -1)
        in_b2 = jnp.any(g2[:, None] == gb[None], -1)
        in_a2 = jnp.any(g2[:, None] == ga[None], -1)
        in_b1 = jnp.any(g1[:, None] == gb[None], -1)
        hit = ((in_a1 & in_b2) | (in_a2 & in_b1)) & (c.dist <= tol)
        return jnp.any(hit) & (state.frame > 0)

    def is_grasped(self, state: State, object_geoms: int | np.ndarray) -> jax.Array:
        """Both finger pads touch the object (RLBench's grasp detection, re-implemented with contacts)."""
        return self.in_contact(state, self.pad_geoms[0], object_geoms) & self.in_contact(
            state, self.pad_geoms[1], object_geoms
        )

    @property
    def renderer(self):
        if self._renderer is None:
            from envs.render import RayCaster

            self._renderer = RayCaster(self.mj_model)
        return self._renderer

    def geom_rgba(self, state: State) -> jax.Array:
        """(ngeom, 4) colours of this scene (tasks with colour variations override it; default: the model's)."""
        return jnp.asarray(self.mj_model.geom_rgba, jnp.float32)

    def render(self, state: State, rig, height: int, width: int):
        """Obs(rgb (V,H,W,3), depth (V,H,W), seg (V,H,W)) of this scene through ``rig`` (envs.cameras.Rig)."""
        return self.renderer.render(state.data.geom_xpos, state.data.geom_xmat, rig, height, width,
                                    geom_rgba=self.geom_rgba(state))

    def kinematics(self, qpos: jax.Array) -> Any:
        """Data with geom poses for a stored qpos (to re-render any frame of a recorded episode)."""
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos)
        return mjx.kinematics(self.mjx_model, data)

    def render_qpos(self, qpos: jax.Array, rig, height: int, width: int, geom_rgba: jax.Array | None = None):
        """Render a stored state (qpos (nq,)); ``geom_rgba`` (ngeom, 4): the episode's colours (episodes store them)."""
        d = self.kinematics(qpos)
        return self.renderer.render(d.geom_xpos, d.geom_xmat, rig, height, width, geom_rgba=geom_rgba)

    # ---------------------------------------------------------------- batching helpers
    def batched(self, fn: Callable, *static) -> Callable:
        """``jax.jit(jax.vmap(fn))`` over the leading axis of every argument (physics: ``physics_options()``)."""
        return jax.jit(jax.vmap(fn), compiler_options=physics_options())
