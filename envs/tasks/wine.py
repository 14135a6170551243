"""The wine scene and its task ``place_wine_at_rack_location`` (RLBench namesake, the paper's "stack wine bottle";
re-implemented).

Scene:
- a wine rack: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), a low cradle of two
  parallel round bars (collision capsules of radius 1 cm, 15 cm long end to end along the rack's local x, axes
  5 cm apart and 3 cm above the table, tops at 4 cm) on four posts over a base plate (posts and plate visual). The
  slot is the groove between the bars; its axis is the rack's local x. The bottle rests on both bars with its axis
  3.8 cm from each bar's axis (``SLOT_Z`` = 5.86 cm). Round bars centre the bottle: released with its axis anywhere
  between the bars' axes (|local y| < 2.5 cm) it rolls into the groove (flat-topped box bars held a bottle released
  1.9 cm off-centre lying on a bar's top face, MJX);
- a wine bottle: a free body (100 g), a capsule (radius 2.8 cm, 15.6 cm long end to end) along its local x with a
  visual neck, foil and label; it starts lying on the table (a capsule cannot stand on its round end). Its
  contact is ``GRIP_CONTACT`` with a stiffer impedance (``BOTTLE_CONTACT``).
Colliding pairs: bottle vs table, both bars, palm, 2 pads; bars vs 2 pads; gripper vs table (13), all
capsule-capsule, capsule-box, capsule-plane or box-plane (no cylinder). Left out: the rack vs the palm (the palm,
3 cm above the TCP, stays 6 cm above the bars when the bottle is put in the slot; the pads meet the bars first).

One variation, "stack wine bottle" (as in the paper's table). Rack (|x|, |y| <= 0.12 m) and bottle (<= 0.19 m)
spawn at random positions (centres at least 23 cm apart) and yaws; ``state.info``: ``target`` () zeros.
Success: the bottle's centre in the slot (rack frame: |local x| <= 3 cm along the slot, |local y| <= 1.2 cm
across it, height SLOT_Z + [-1.2, +1.5] cm), its axis within 15 deg of the slot's axis (either way round), and
nothing grasped.
Expert (6 keyframes, ``envs.tasks.expert.pick_and_place``): above the bottle's centre with the TCP x along its
axis (the pads close across it), grasp with the TCP 2 mm above its axis (TCP z = 3 cm: fingertips 8 mm below the
axis, the palm 4 mm above the bottle's top: flat pads must hold a round body well below their tips), lift to 0.2 m,
carry over the slot's centre turning to the slot's axis (the smaller turn), lower and release 6 mm above the
resting height, retreat straight up.

Choices where RLBench and the paper are silent: a one-slot cradle instead of RLBench's multi-slot rack (one
variation), the bottle lying on the table at the start (a top-down grasp across its body), its size and mass
(a 300 g, 6 cm bottle gripped at its axis crept 1.3 cm down between the pads in one carry, CPU MuJoCo). The
radius 2.8 cm fixes the grasp: the gripper reaches 4 cm from palm to fingertips, so a lying round body leaves a
TCP window of a few millimetres (palm clear of its top, tips well below its axis); in MJX a grasp with the TCP
5 mm above the axis (tips 5 mm below it) dropped or let slip (1.2 cm) the bottle in most carries, one 2 mm above
held it in all. At radius 2.8 cm that good grasp is at TCP z = 3 cm, a voxel centre of the policy's D = 32 grid
(2 cm voxels of SCENE_BOUNDS, z from -0.04 m), so the oracle agent (keyframes snapped to voxel centres) grasps
exactly as the expert; at radius 2.5 cm the snapped grasp was 8 mm higher than the expert's and the oracle
succeeded 21/32 (the expert 32/32). The turn onto the slot's axis happens during the carry, not while lowering
(a turn while lowering left one oracle bottle lying 16 deg across the slot, MJX).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import pick_and_place
from envs.tasks.grasp import fold_yaw
from envs.tasks.layout import in_box, sample_separated
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

ALONG_X = (0.70710678, 0, 0.70710678, 0)  # turns a capsule's z axis onto x
BOTTLE_R = 0.028
BOTTLE_HALF = 0.05  # half length of the capsule's cylindrical part (15.6 cm end to end)
BOTTLE_MASS = 0.1
BAR_R = 0.01  # the bars: capsules of radius 1 cm along the rack's local x, 15 cm end to end
BAR_HALF = 0.065  # half length of a bar's cylindrical part
BAR_Y = 0.025  # bar axes at local y = +-BAR_Y
BAR_TOP = 0.04
BAR_Z = BAR_TOP - BAR_R  # bar axes 3 cm above the table
# bottle axis height resting on both bars (0.0586 m): its axis 3.8 cm (BOTTLE_R + BAR_R) from each bar's axis
SLOT_Z = BAR_Z + float(np.sqrt((BOTTLE_R + BAR_R) ** 2 - BAR_Y**2))
LIFT_Z = 0.20
GRASP_DZ = 0.002  # TCP above the bottle's axis at the grasp (z = 3 cm: the palm clears its top by 4 mm)
DROP_DZ = 0.006

REGION_HALF = (0.03, 0.012)
REGION_Z = (SLOT_Z - 0.012, SLOT_Z + 0.015)
AXIS_COS = float(np.cos(np.deg2rad(15.0)))
# GRIP_CONTACT with a stiffer impedance (solimp 0.95..0.99): flat pads hold a round body by two contact lines, and
# at MuJoCo's default solimp the bottle crept 1.3 cm down between the pads during one lift and carry (CPU MuJoCo).
BOTTLE_CONTACT = dict(GRIP_CONTACT, solimp=(0.95, 0.99, 0.001))


class WineScene(TaskEnv):
    scene_name = "wine"

    def add_scene(self, b: S.SceneBuilder) -> None:
        wood, metal = (0.55, 0.38, 0.22, 1), (0.35, 0.33, 0.32, 1)
        bx = BAR_HALF + BAR_R
        bars, posts = [], []
        for k, sy in enumerate((1.0, -1.0)):
            y = sy * BAR_Y
            bars.append(S.geom(f"rack_bar{k}", "capsule", (BAR_R, BAR_HALF), pos=(0, y, BAR_Z), quat=ALONG_X,
                               rgba=wood, category=S.FIXTURE))
            for j, sx in enumerate((1.0, -1.0)):
                ph = (BAR_TOP - 2 * BAR_R - 0.006) / 2
                posts.append(S.visual(f"rack_post{k}{j}", "box", (0.008, 0.008, ph),
                                      pos=(sx * (bx - 0.01), y, 0.006 + ph), rgba=wood))
        b.add_body(
            f"""<body name="rack" pos="0 0 0">
            {planar_fixture_joints("rack")}
            <inertial pos="0 0 0.02" mass="1" diaginertia="0.003 0.003 0.003"/>
            {S.visual("rack_base", "box", (bx + 0.01, BAR_Y + 0.02, 0.003), pos=(0, 0, 0.003), rgba=metal)}
            {chr(10).join(bars)}
            {chr(10).join(posts)}
            </body>"""
        )
        b.exclude("rack", "hand")
        glass, foil, label = (0.12, 0.3, 0.16, 1), (0.55, 0.08, 0.12, 1), (0.92, 0.88, 0.78, 1)
        neck_at = BOTTLE_HALF + BOTTLE_R
        iner = BOTTLE_MASS * np.array([0.5 * BOTTLE_R**2, 0.0025, 0.0025])
        b.add_body(
            f"""<body name="bottle" pos="0 0.2 {BOTTLE_R}"><freejoint name="bottle_free"/>
            <inertial pos="0 0 0" mass="{BOTTLE_MASS}" diaginertia="{S._fmt(iner)}"/>
            {S.geom("bottle", "capsule", (BOTTLE_R, BOTTLE_HALF), quat=ALONG_X, rgba=glass, category=S.OBJECT,
                    **BOTTLE_CONTACT)}
            {S.visual("bottle_label", "cylinder", (BOTTLE_R + 0.001, 0.03), pos=(-0.01, 0, 0), quat=ALONG_X,
                      rgba=label)}
            {S.visual("bottle_neck", "cylinder", (0.012, 0.025), pos=(neck_at + 0.015, 0, 0), quat=ALONG_X,
                      rgba=glass)}
            {S.visual("bottle_foil", "cylinder", (0.013, 0.012), pos=(neck_at + 0.035, 0, 0), quat=ALONG_X,
                      rgba=foil)}
            </body>"""
        )

    def __init__(self, config=None):
        super().__init__(config)
        self.bottle_body = self.body_id("bottle")
        self.rack_body = self.body_id("rack")
        self.bottle_geom = self.geom_id("bottle")

    def sample_layout(self, key, variation):
        k_xy, k_yaw = jax.random.split(key)
        rack = jax.random.uniform(k_xy, (2,), minval=-0.12, maxval=0.12)
        bottle = sample_separated(jax.random.fold_in(k_xy, 1), 1, (-0.19, -0.19), (0.19, 0.19), 0.0,
                                  fixed=rack[None], fixed_dist=0.23)[0]
        yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "rack_x", rack[0])
        qpos = self.set_joint(qpos, "rack_y", rack[1])
        qpos = self.set_joint(qpos, "rack_yaw", yaw[0])
        qpos = self.set_free(qpos, "bottle", jnp.array([bottle[0], bottle[1], BOTTLE_R]), yaw[1])
        return qpos, {"target": jnp.zeros((), jnp.int32)}

    def slot_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """The slot's centre (2,) and the yaw () of its axis."""
        return state.data.xpos[self.rack_body, :2], quat_yaw(state.data.xquat[self.rack_body])

    def bottle_axis(self, state: State) -> jax.Array:
        """(3,) unit world direction of the bottle's axis (its local x)."""
        return jnp.reshape(state.data.xmat[self.bottle_body], (3, 3))[:, 0]


class PlaceWine(WineScene):
    """``place_wine_at_rack_location``: "stack wine bottle" (see the module docstring)."""

    name = "place_wine_at_rack_location"
    num_variations = 1
    num_expert_keyframes = 6

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return "stack wine bottle"

    def in_target_region(self, state: State) -> jax.Array:
        c, yaw = self.slot_pose(state)
        inside = in_box(state.data.xpos[self.bottle_body], c, yaw, REGION_HALF, REGION_Z)
        slot_axis = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0])
        return inside & (jnp.abs(jnp.dot(self.bottle_axis(state), slot_axis)) >= AXIS_COS)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & ~self.is_grasped(state, self.bottle_geom)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        pos = state.data.xpos[self.bottle_body]
        g_yaw = fold_yaw(quat_yaw(state.data.xquat[self.bottle_body]))  # TCP x along the bottle's axis
        c, s_yaw = self.slot_pose(state)
        p_yaw = g_yaw + fold_yaw(s_yaw - g_yaw)  # the smaller turn onto the slot's axis
        grasp_z = pos[2] + GRASP_DZ
        place_z = SLOT_Z + GRASP_DZ + DROP_DZ
        return pick_and_place(pos[:2], grasp_z, g_yaw, c, place_z, p_yaw, lift_z=LIFT_Z)
