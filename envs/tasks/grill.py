"""The grill scene and its two tasks, ``meat_off_grill`` and ``meat_on_grill`` (RLBench namesakes, re-implemented).

Scene (one MJCF for both tasks):
- a tabletop grill: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), 15 x 22 cm, 5 cm
  tall; one collision box, with visual coals and grill bars on top. Its frame: local x along the short side
  (local -x faces the robot at zero yaw), local y along the long side;
- a chicken drumstick: a free body (120 g) whose collision box (9 x 4.8 x 3.4 cm) carries visual capsules
  (meat and bone);
- a steak: a free box (150 g, 9 x 6 x 2 cm).
Every colliding part is a box (MJX-JAX collides boxes cheaply; see envs/tasks/jars.py). Colliding pairs: each
meat vs table, grill, gripper (palm, 2 pads); steak vs chicken; grill vs pads; gripper vs table (16; grill vs
palm is excluded: the grill is wider than the open gripper, so a pad meets it first).

Variations: 0 chicken, 1 steak (RLBench's order). Both tasks build the identical model; in ``meat_off_grill``
both meats lie side by side on the grill, in ``meat_on_grill`` both lie on the table in front of the grill
(the robot side), pointing at it. ``state.info``: ``target`` () body index of the variation's meat (0 chicken,
1 steak), ``slots`` (2,) which side (-1/+1 along the grill's local y) each meat occupies.
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import pick_and_place
from envs.tasks.grasp import FINGERTIP_BELOW_TCP, fold_yaw
from envs.tasks.layout import in_box, to_local, to_world
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

MEATS = ("chicken", "steak")
ALONG_X = (0.70710678, 0, 0.70710678, 0)  # turns a capsule's z axis onto x
GRILL_HX, GRILL_HY, GRILL_H = 0.075, 0.11, 0.05  # grill half extents (local x, y) and height (m)
CHICKEN_HALF = (0.045, 0.024, 0.017)
STEAK_HALF = (0.045, 0.03, 0.01)
MEAT_HALF = np.array([CHICKEN_HALF, STEAK_HALF], np.float32)  # (2, 3)
SLOT_Y = 0.055  # meats sit at local y = +-SLOT_Y (on the grill and on the table)
TABLE_X = -(GRILL_HX + 0.07)  # local x of the meats' centres on the table (in front of the grill)
LIFT_Z = 0.20
FINGERTIP_CLEAR = 0.004  # fingertips stay this far above a meat's support surface when grasping
DROP_DZ = 0.006  # meats are released with their bottom this far above the support

# Success regions (grill frame; documented in the task docstrings)
ON_HALF = (GRILL_HX - 0.02, GRILL_HY - 0.02)  # meat centre over the grill top, 2 cm inside its edges ...
ON_Z = (GRILL_H, GRILL_H + 0.04)  # ... and resting on it (centre less than 4 cm above the top)
OFF_X = (-(GRILL_HX + 0.15), -(GRILL_HX + 0.02))  # meat centre in the strip in front of the grill ...
OFF_HALF_Y = 0.13
OFF_MAX_Z = 0.03  # ... lying on the table


class GrillScene(TaskEnv):
    """A grill, a chicken drumstick and a steak (see the module docstring)."""

    scene_name = "grill"
    num_variations = 2
    meats_on_grill = True
    num_expert_keyframes = 6

    def add_scene(self, b: S.SceneBuilder) -> None:
        bars = "\n".join(
            S.visual(f"grill_bar{k}", "box", (0.0035, GRILL_HY - 0.006, 0.003), pos=(x, 0, GRILL_H / 2 - 0.003),
                     rgba=(0.42, 0.42, 0.45, 1))
            for k, x in enumerate(np.linspace(-0.06, 0.06, 5))
        )
        b.add_body(
            f"""<body name="grill" pos="0.05 0 {GRILL_H / 2}">
            {planar_fixture_joints("grill")}
            <inertial pos="0 0 0" mass="3" diaginertia="0.02 0.02 0.02"/>
            {S.visual("grill_body", "box", (GRILL_HX, GRILL_HY, GRILL_H / 2 - 0.003), pos=(0, 0, -0.003),
                      rgba=(0.12, 0.12, 0.13, 1))}
            {S.visual("grill_coals", "box", (GRILL_HX - 0.008, GRILL_HY - 0.008, 0.001),
                      pos=(0, 0, GRILL_H / 2 - 0.005), rgba=(0.85, 0.32, 0.08, 1))}
            {bars}
            {S.collision_twin("grill_col", "box", (GRILL_HX, GRILL_HY, GRILL_H / 2), category=S.FIXTURE)}
            </body>"""
        )
        # Left out (cost): grill vs palm. The grill is wider than the open gripper, so a pad meets it first.
        b.exclude("grill", "hand")
        cx, cy, cz = CHICKEN_HALF
        b.add_body(
            f"""<body name="chicken" pos="-0.1 0.06 {cz}"><freejoint name="chicken_free"/>
            <inertial pos="0 0 0" mass="0.12" diaginertia="4e-5 1e-4 1e-4"/>
            {S.visual("chicken_meat", "capsule", (cz, 0.024), pos=(0.004, 0, 0), quat=ALONG_X,
                      rgba=(0.86, 0.58, 0.28, 1))}
            {S.visual("chicken_bone", "capsule", (0.006, 0.008), pos=(-0.031, 0, 0.002), quat=ALONG_X,
                      rgba=(0.95, 0.93, 0.86, 1))}
            {S.collision_twin("chicken_col", "box", CHICKEN_HALF, category=S.OBJECT, **GRIP_CONTACT)}
            </body>"""
        )
        b.add_body(
            f"""<body name="steak" pos="-0.1 -0.06 {STEAK_HALF[2]}"><freejoint name="steak_free"/>
            <inertial pos="0 0 0" mass="0.15" diaginertia="5e-5 1e-4 1.4e-4"/>
            {S.geom("steak", "box", STEAK_HALF, rgba=(0.55, 0.16, 0.13, 1), category=S.OBJECT, **GRIP_CONTACT)}
            {S.visual("steak_fat", "box", (0.004, STEAK_HALF[1] - 0.002, STEAK_HALF[2] + 0.0005),
                      pos=(STEAK_HALF[0] - 0.0035, 0, 0), rgba=(0.93, 0.85, 0.75, 1))}
            </body>"""
        )

    def __init__(self, config=None):
        super().__init__(config)
        self.meat_bodies = np.array([self.body_id(m) for m in MEATS])
        self.meat_geoms = np.array([self.geom_id("chicken_col"), self.geom_id("steak")])
        self.grill_body = self.body_id("grill")

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return cls.template.format(meat=MEATS[variation])

    # --------------------------------------------------------------- layout
    def sample_layout(self, key, variation):
        k_g, k_yaw, k_slot, k_j, k_flip = jax.random.split(key, 5)
        g_xy = jax.random.uniform(k_g, (2,), minval=jnp.array([0.0, -0.06]), maxval=jnp.array([0.08, 0.06]))
        g_yaw = jax.random.uniform(k_yaw, (), minval=-0.35, maxval=0.35)
        swap = jax.random.bernoulli(k_slot)
        slots = jnp.where(swap, jnp.array([1.0, -1.0]), jnp.array([-1.0, 1.0]))  # (2,) side of chicken, steak
        jit = jax.random.uniform(k_j, (2, 3), minval=-1.0, maxval=1.0) * jnp.array([0.01, 0.004, 0.12])
        flip = jnp.where(jax.random.bernoulli(k_flip, 0.5, (2,)), jnp.pi, 0.0)
        base_x = 0.0 if self.meats_on_grill else TABLE_X
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "grill_x", g_xy[0] - 0.05)  # the body's model position is x = 0.05
        qpos = self.set_joint(qpos, "grill_y", g_xy[1])
        qpos = self.set_joint(qpos, "grill_yaw", g_yaw)
        for i, m in enumerate(MEATS):
            loc = jnp.stack([base_x + jit[i, 0], slots[i] * SLOT_Y + jit[i, 1]])
            xy = to_world(loc, g_xy, g_yaw)
            z = MEAT_HALF[i, 2] + (GRILL_H if self.meats_on_grill else 0.0)
            qpos = self.set_free(qpos, m, jnp.array([xy[0], xy[1], z]), g_yaw + jit[i, 2] + flip[i])
        info = {"target": jnp.asarray(variation, jnp.int32), "slots": slots.astype(jnp.float32)}
        return qpos, info

    # --------------------------------------------------------------- state helpers
    def grill_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Grill centre (2,) and yaw ()."""
        return state.data.xpos[self.grill_body, :2], quat_yaw(state.data.xquat[self.grill_body])

    def meat_pose(self, state: State, i: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Meat ``i`` centre (3,) and yaw ()."""
        b = jnp.asarray(self.meat_bodies)[i]
        return state.data.xpos[b], quat_yaw(state.data.xquat[b])

    def target_meat(self, state: State, variation) -> jax.Array:
        return state.info["target"] if variation is None else jnp.asarray(variation, jnp.int32)

    def nothing_grasped(self, state: State) -> jax.Array:
        return ~self.is_grasped(state, self.meat_geoms)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.nothing_grasped(state)

    @abc.abstractmethod
    def place_target(self, state: State, i: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Where the expert puts meat ``i``: centre xy (2,), support height (), gripper yaw or nan (keep)."""

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        i = self.target_meat(state, variation)
        pos, yaw = self.meat_pose(state, i)
        half = jnp.asarray(MEAT_HALF)[i]
        bottom = pos[2] - half[2]
        grasp_z = jnp.maximum(pos[2], bottom + FINGERTIP_BELOW_TCP + FINGERTIP_CLEAR)
        tcp_above_bottom = grasp_z - bottom
        g_yaw = fold_yaw(yaw)  # TCP x along the meat's long axis: fingers close across its width
        spot, support_z, place_yaw = self.place_target(state, i)
        place_yaw = jnp.where(jnp.isnan(place_yaw), g_yaw, place_yaw)
        # rotate through the smaller angle (a parallel gripper is symmetric under a half turn)
        place_yaw = g_yaw + fold_yaw(place_yaw - g_yaw)
        place_z = support_z + tcp_above_bottom + DROP_DZ
        return pick_and_place(pos[:2], grasp_z, g_yaw, spot, place_z, place_yaw, lift_z=LIFT_Z)


class MeatOffGrill(GrillScene):
    """``meat_off_grill``: "take the <meat> off the grill". Both meats start on the grill.

    Success: the target meat's centre in the strip in front of the grill (grill frame: local x in
    [-0.225, -0.095] m, |local y| <= 0.13 m), below 3 cm (lying on the table), and nothing grasped.
    Expert (6 keyframes): above the meat, grasp across its width, lift to 0.2 m, over the table 7 cm in front of
    the grill (the meat's long axis turned towards the grill, so the palm's narrow side faces it), lower and
    release 6 mm above the table, retreat straight up.
    """

    name = "meat_off_grill"
    template = "take the {meat} off the grill"
    meats_on_grill = True

    def in_target_region(self, state: State) -> jax.Array:
        g_xy, g_yaw = self.grill_pose(state)
        pos, _ = self.meat_pose(state, state.info["target"])
        loc = to_local(pos[:2], g_xy, g_yaw)
        return (loc[0] >= OFF_X[0]) & (loc[0] <= OFF_X[1]) & (jnp.abs(loc[1]) <= OFF_HALF_Y) & (pos[2] <= OFF_MAX_Z)

    def place_target(self, state, i):
        g_xy, g_yaw = self.grill_pose(state)
        loc = jnp.stack([TABLE_X, state.info["slots"][i] * SLOT_Y])
        return to_world(loc, g_xy, g_yaw), jnp.zeros(()), fold_yaw(g_yaw)


class MeatOnGrill(GrillScene):
    """``meat_on_grill``: "put the <meat> on the grill". Both meats start on the table in front of the grill.

    Success: the target meat's centre over the grill top at least 2 cm inside its edges (grill frame: |local x|
    <= 0.055 m, |local y| <= 0.09 m), at most 4 cm above the top (resting on it), and nothing grasped.
    Expert (6 keyframes): above the meat, grasp across its width, lift to 0.2 m, over the grill's centre (same
    yaw), lower and release 6 mm above the grill top, retreat straight up.
    """

    name = "meat_on_grill"
    template = "put the {meat} on the grill"
    meats_on_grill = False

    def in_target_region(self, state: State) -> jax.Array:
        g_xy, g_yaw = self.grill_pose(state)
        pos, _ = self.meat_pose(state, state.info["target"])
        return in_box(pos, g_xy, g_yaw, ON_HALF, ON_Z)

    def place_target(self, state, i):
        g_xy, _ = self.grill_pose(state)
        return g_xy, jnp.asarray(GRILL_H, jnp.float32), jnp.asarray(jnp.nan, jnp.float32)
