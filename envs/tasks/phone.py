"""The phone scene and its task ``phone_on_base`` (RLBench namesake, re-implemented).

Scene:
- a charging base: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), a 17 x 9 x 2 cm box
  with a lighter charging pad drawn on top;
- a phone in a rugged case: a free box (150 g, 14 x 6.4 x 1.7 cm) with a screen drawn on its face.
Colliding pairs: phone vs table, base, gripper (palm, 2 pads); base vs gripper; gripper vs table (11), all
box-box or plane-box.

One variation, "put the phone on the base". Both objects spawn at random positions and yaws (centres at least
19 cm apart).
Success: the phone's centre over the base (base frame: |local x| <= 4 cm along its length, |local y| <= 2.5 cm
across), at height [2, 4.5] cm (lying on the base's top at 2 cm), and nothing grasped.
Expert (6 keyframes): above the phone, grasp across its width (fingertips 3 mm above the table), lift to
0.2 m, over the base, turn to the base's yaw while lowering and release 6 mm above the base's top, retreat
straight up. (Turning while translating horizontally made the phone slip out of the pads in CPU MuJoCo runs;
turning on the way down did not.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import pick_and_place
from envs.tasks.grasp import FINGERTIP_BELOW_TCP, fold_yaw
from envs.tasks.layout import in_box, sample_separated
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

BASE_HALF = (0.085, 0.045, 0.01)
BASE_TOP = 2 * BASE_HALF[2]
PHONE_HALF = (0.07, 0.032, 0.0085)
LIFT_Z = 0.20
FINGERTIP_CLEAR = 0.003
DROP_DZ = 0.006
REGION_HALF = (0.04, 0.025)
REGION_Z = (BASE_TOP, BASE_TOP + 0.025)


class PhoneScene(TaskEnv):
    scene_name = "phone"

    def add_scene(self, b: S.SceneBuilder) -> None:
        bx, by, bz = BASE_HALF
        px, py, pz = PHONE_HALF
        b.add_body(
            f"""<body name="base" pos="0 0 {bz}">
            {planar_fixture_joints("base")}
            <inertial pos="0 0 0" mass="1" diaginertia="0.003 0.003 0.003"/>
            {S.geom("base", "box", BASE_HALF, rgba=(0.22, 0.23, 0.26, 1), category=S.FIXTURE)}
            {S.visual("base_pad", "box", (bx - 0.01, by - 0.008, 0.0005), pos=(0, 0, bz), rgba=(0.45, 0.62, 0.7, 1))}
            </body>"""
        )
        b.add_body(
            f"""<body name="phone" pos="0 0.15 {pz}"><freejoint name="phone_free"/>
            <inertial pos="0 0 0" mass="0.15" diaginertia="5e-5 2.5e-4 3e-4"/>
            {S.geom("phone", "box", PHONE_HALF, rgba=(0.08, 0.08, 0.09, 1), category=S.OBJECT, **GRIP_CONTACT)}
            {S.visual("phone_screen", "box", (px - 0.006, py - 0.004, 0.0005), pos=(0, 0, pz),
                      rgba=(0.15, 0.22, 0.35, 1))}
            </body>"""
        )

    def __init__(self, config=None):
        super().__init__(config)
        self.phone_body = self.body_id("phone")
        self.base_body = self.body_id("base")
        self.phone_geom = self.geom_id("phone")

    def sample_layout(self, key, variation):
        k_xy, k_yaw = jax.random.split(key)
        lim = 0.18
        xy = sample_separated(k_xy, 2, (-lim, -lim), (lim, lim), 0.19)
        yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "base_x", xy[0, 0])
        qpos = self.set_joint(qpos, "base_y", xy[0, 1])
        qpos = self.set_joint(qpos, "base_yaw", yaw[0])
        qpos = self.set_free(qpos, "phone", jnp.array([xy[1, 0], xy[1, 1], PHONE_HALF[2]]), yaw[1])
        return qpos, {"target": jnp.zeros((), jnp.int32)}


class PhoneOnBase(PhoneScene):
    """``phone_on_base``: "put the phone on the base" (see the module docstring)."""

    name = "phone_on_base"
    num_variations = 1
    num_expert_keyframes = 6

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return "put the phone on the base"

    def in_target_region(self, state: State) -> jax.Array:
        base = state.data.xpos[self.base_body]
        yaw = quat_yaw(state.data.xquat[self.base_body])
        return in_box(state.data.xpos[self.phone_body], base[:2], yaw, REGION_HALF, REGION_Z)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & ~self.is_grasped(state, self.phone_geom)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        pos = state.data.xpos[self.phone_body]
        g_yaw = fold_yaw(quat_yaw(state.data.xquat[self.phone_body]))
        bottom = pos[2] - PHONE_HALF[2]
        grasp_z = jnp.maximum(pos[2], bottom + FINGERTIP_BELOW_TCP + FINGERTIP_CLEAR)
        base = state.data.xpos[self.base_body]
        b_yaw = quat_yaw(state.data.xquat[self.base_body])
        p_yaw = g_yaw + fold_yaw(b_yaw - g_yaw)
        place_z = BASE_TOP + (grasp_z - bottom) + DROP_DZ
        # Transport without turning; turn to the base's yaw while lowering (see the module docstring).
        return pick_and_place(pos[:2], grasp_z, g_yaw, base[:2], place_z, p_yaw, lift_z=LIFT_Z, transport_yaw=g_yaw)
