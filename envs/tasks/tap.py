"""The tap scene and its task ``turn_tap`` (RLBench namesake, re-implemented).

Scene: a two-handle tap on a base plate, placed per episode on damped planar joints
(``envs.tasks.mjcf.planar_fixture_joints``). Tap frame: local -x faces the robot at zero yaw (the spout points at it),
local +y is the robot's left. Parts:
- a base plate (8 x 22 x 2 cm, visual only: a pad pushed down next to the tap stops at the table, 2 cm lower,
  which saves 3 of 18 colliding pairs), a vertical pipe (visual cylinder, collision box) and a spout (visual
  capsule, collision box) reaching towards the robot; the pipe and spout stay below 10 cm;
- two handles, ``left`` (local y = +7 cm) and ``right`` (y = -7 cm), each a 7 cm lever bar (collision box,
  1.8 cm wide) on top of a riser, turning about its vertical axis on a hinge (damping, a little friction).
  A red marker (left, hot) or blue marker (right, cold) sits on each hub.
Colliding pairs: pipe, spout and both handles vs the gripper (palm, 2 pads); gripper vs table (15), all
box-box or plane-box.

Variations: 0 left, 1 right. Handle angles start at random in [-45, 45] deg; ``state.info['q0']`` (2,) keeps
them. Success (RLBench's JointCondition): the target handle turned by more than pi/2 from its initial angle,
|q - q0| > pi/2. Nothing-grasped is not part of it (as in RLBench).
Expert (5 keyframes): above the handle's hub, grasp the bar across its width at the hub (the TCP on the hinge
axis, so turning the gripper about its approach axis turns the handle without translating), turn by 110 deg
counter-clockwise seen from above (always the same way: see ``expert_keyframes``), release, retreat straight up.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import keyframes
from envs.tasks.grasp import fold_yaw
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

SIDES = ("left", "right")
HANDLE_Y = 0.07  # handle axes at local y = +-7 cm
BAR_Z = 0.095  # handle bar centre height (m)
BAR_HALF = (0.035, 0.009, 0.007)
TURN = np.deg2rad(110.0)  # expert turn (success needs > 90 deg)
THRESHOLD = np.pi / 2
Q0_RANGE = np.pi / 4


class TapScene(TaskEnv):
    scene_name = "tap"

    def add_scene(self, b: S.SceneBuilder) -> None:
        chrome = (0.72, 0.74, 0.78, 1)
        riser_half = (BAR_Z - 0.02) / 2  # risers from the plate (z = 0.016) up into the bar
        handles = []
        for side, sy, mark in (("left", 1.0, (0.85, 0.1, 0.1, 1)), ("right", -1.0, (0.1, 0.25, 0.9, 1))):
            y = sy * HANDLE_Y
            handles.append(
                f"""{S.visual(f"riser_{side}", "cylinder", (0.008, riser_half), pos=(0, y, 0.016 + riser_half),
                           rgba=chrome)}
                <body name="handle_{side}" pos="0 {y} {BAR_Z}">
                  <joint name="handle_{side}" type="hinge" axis="0 0 1" damping="0.05" armature="0.0005"
                         frictionloss="0.01"/>
                  <inertial pos="0 0 0" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
                  {S.geom(f"handle_{side}_bar", "box", BAR_HALF, rgba=chrome, category=S.FIXTURE, **GRIP_CONTACT)}
                  {S.visual(f"handle_{side}_hub", "cylinder", (0.0085, BAR_HALF[2] + 0.003), rgba=chrome)}
                  {S.visual(f"handle_{side}_mark", "cylinder", (0.005, 0.001), pos=(0, 0, BAR_HALF[2] + 0.003),
                            rgba=mark)}
                </body>"""
            )
        b.add_body(
            f"""<body name="tap" pos="0 0 0">
            {planar_fixture_joints("tap")}
            <inertial pos="0 0 0.03" mass="2" diaginertia="0.01 0.01 0.01"/>
            {S.visual("tap_base", "box", (0.04, 0.11, 0.01), pos=(0, 0, 0.01), rgba=(0.55, 0.56, 0.6, 1))}
            {S.visual("tap_pipe", "cylinder", (0.016, 0.03), pos=(0, 0, 0.05), rgba=chrome)}
            {S.collision_twin("tap_pipe_col", "box", (0.014, 0.014, 0.03), pos=(0, 0, 0.05), category=S.FIXTURE)}
            {S.visual("tap_spout", "capsule", (0.011, 0.035), pos=(-0.035, 0, 0.078),
                      quat=(0.70710678, 0, 0.70710678, 0), rgba=chrome)}
            {S.collision_twin("tap_spout_col", "box", (0.046, 0.01, 0.01), pos=(-0.035, 0, 0.078), category=S.FIXTURE)}
            {chr(10).join(handles)}
            </body>"""
        )

    def __init__(self, config=None):
        super().__init__(config)
        self.handle_qpos = np.array([self.joint_qpos(f"handle_{s}") for s in SIDES])
        self.handle_bodies = np.array([self.body_id(f"handle_{s}") for s in SIDES])

    def sample_layout(self, key, variation):
        k_xy, k_yaw, k_q = jax.random.split(key, 3)
        xy = jax.random.uniform(k_xy, (2,), minval=jnp.array([-0.05, -0.08]), maxval=jnp.array([0.10, 0.08]))
        yaw = jax.random.uniform(k_yaw, (), minval=-0.5, maxval=0.5)
        q0 = jax.random.uniform(k_q, (2,), minval=-Q0_RANGE, maxval=Q0_RANGE)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "tap_x", xy[0])
        qpos = self.set_joint(qpos, "tap_y", xy[1])
        qpos = self.set_joint(qpos, "tap_yaw", yaw)
        qpos = qpos.at[self.handle_qpos].set(q0)
        return qpos, {"target": jnp.asarray(variation, jnp.int32), "q0": q0.astype(jnp.float32)}

    def handle_angles(self, state: State) -> jax.Array:
        """(2,) hinge angles (rad) of the left and right handles."""
        return state.data.qpos[self.handle_qpos]


class TurnTap(TapScene):
    """``turn_tap``: "turn left tap" / "turn right tap" (see the module docstring)."""

    name = "turn_tap"
    num_variations = 2
    num_expert_keyframes = 5
    expert_version = 2  # 2: the turn is always counter-clockwise (1: its sign followed the handle's yaw)

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return f"turn {SIDES[variation]} tap"

    def in_target_region(self, state: State) -> jax.Array:
        t = state.info["target"]
        return jnp.abs(self.handle_angles(state)[t] - state.info["q0"][t]) > THRESHOLD

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        t = state.info["target"] if variation is None else jnp.asarray(variation, jnp.int32)
        b = jnp.asarray(self.handle_bodies)[t]
        hub = state.data.xpos[b]
        yaw = fold_yaw(quat_yaw(state.data.xquat[b]))  # TCP x along the bar: fingers close across it
        # Always counter-clockwise seen from above. The hinge has no limit, so either direction succeeds, and the
        # mocap's slerp takes the 110-degree path either way. The direction must not depend on the handle's world
        # yaw: under the policy's yaw augmentation (+-45 deg) the same augmented view would then come with turns of
        # either sign. A rule on the sign of the folded yaw made the turn, release and retreat labels bimodal; the
        # best achievable turn-sign accuracy under that augmentation was 76%.
        turn = TURN
        h3 = jnp.array([hub[0], hub[1], 0.0])
        grasp_z = hub[2] + 0.002
        return keyframes(
            [
                (h3 + jnp.array([0, 0, grasp_z + 0.10]), yaw, True, False),  # pre-grasp over the hub
                (h3 + jnp.array([0, 0, grasp_z]), yaw, False, True),  # grasp the bar
                (h3 + jnp.array([0, 0, grasp_z]), yaw + turn, False, True),  # turn 110 deg
                (h3 + jnp.array([0, 0, grasp_z]), yaw + turn, True, True),  # release
                (h3 + jnp.array([0, 0, grasp_z + 0.10]), yaw + turn, True, False),  # retreat
            ]
        )
