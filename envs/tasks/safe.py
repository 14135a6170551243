"""The safe scene and its two tasks, ``put_money_in_safe`` and ``take_money_out_safe`` (RLBench namesakes,
re-implemented).

Scene (one MJCF for both tasks):
- an open safe: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), 16.5 cm deep (local
  x), 28 cm wide (local y), 41.6 cm tall, built from boxes: a floor slab, three shelves (``bottom`` on the floor,
  its top at z = 2 cm; ``middle`` at 15.2 cm; ``top`` at 28.4 cm; 1.2 cm thick), a roof (top at 41.6 cm), a back
  wall and two side walls (1.5 cm thick). Each compartment is 12 cm high, 25 cm wide and 15 cm deep inside. Safe
  frame: origin at the centre of its footprint on the table, local +x points out of the open front, local +y is
  the front's left;
- a stack of bank notes: a free box (100 g, 12 x 6 x 1.8 cm) with a paper band drawn round its middle.

Which way the safe opens: towards +x, the front camera's side (the camera looks from +x at the robot base, which
sits at -x, ``envs.workspace``). The policy sees the scene through that one camera; a safe opening towards the robot
would hide the shelves' contents behind its back wall, and the floating gripper has no arm that would have to
reach round the safe to get at an opening on the +x side. The safe's yaw varies by +-0.2 rad.

Colliding pairs (23, all box-box or plane-box): notes vs table, palm, both pads (4); gripper (palm, pads) vs table
(3); notes vs every safe part but the floor (7; the floor slab under the bottom shelf is drawn, not collided);
pads vs the three shelves (6); palm vs the middle and top shelves and the roof (3). Left out (each safe part sits
on a child body of the safe so that contact excludes can pick them; see ``add_scene``): the gripper vs the back and
side walls (the expert reaches straight in, square to the opening, and the palm, 20 cm wide, fits the 25 cm
compartments with 2.5 cm to spare on each side), the pads vs the roof (the palm sits above them) and the palm vs
the bottom shelf (the pads sit below it).

Variations (both tasks, in this order): the shelf, 0 bottom, 1 middle, 2 top. ``state.info['target']`` () int32,
the variation's shelf index.
- ``put_money_in_safe``: "put the money away in the safe on the {shelf} shelf". The notes start on the table in
  front of the opening (12-20 cm in front of it, within 10 cm of its centre line, any yaw).
- ``take_money_out_safe``: "take the money out of the {shelf} shelf and place it on the table". The notes start on
  the named shelf, long side along the safe's depth, centred within 8 mm (yaw within 0.1 rad of the safe's).

Grasp, and why top-down: the pads are 4 cm long and the palm 4 cm tall, and a top-down grasp closes across the
notes' 6 cm width with the fingertips 3 mm above the shelf, the palm 7 cm above the TCP: the gripper holding the
notes needs 10.8 cm of a compartment's 12 (``ENTRY_DZ``). It is the grasp the other experts use, and it holds in
MJX; a horizontal approach would pinch the 1.8 cm stack between 1.6 cm tall pads a few millimetres above the shelf.
The notes' long side lies along the safe's depth, so the fingers open across the safe (the palm's 20 cm runs
along the compartment's width) and the open pads slide out past the notes' sides after a release.

Choices where the paper and RLBench are silent: the safe has no door (it stands open); the three compartments are
equally high, 12 cm, the least the held notes need (above), which keeps the roof below 0.45 m; the put expert
places the notes in the middle of the shelf, the take expert 14 cm in front of the opening; success tests the
notes' centre against regions (the task classes) instead of RLBench's proximity sensors. ``max_contact_points`` 16:
at most 12 contacts at once were counted in CPU MuJoCo over expert episodes (the notes between both pads touching
a shelf or the table; MJX makes at most 4 per box pair).
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs import workspace
from envs.tasks.base import TaskEnv
from envs.tasks.expert import APPROACH_DZ, keyframes
from envs.tasks.grasp import FINGERTIP_BELOW_TCP, fold_yaw
from envs.tasks.layout import in_box, to_local, to_world
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

SHELVES = ("bottom", "middle", "top")
# Safe geometry (safe frame, m)
HALF_DEPTH, HALF_WIDTH = 0.0825, 0.14  # outer half extents along local x (depth) and y (width)
WALL = 0.015  # back and side walls
SLAB = 0.012  # shelves and roof
FLOOR = 0.008  # the floor slab under the bottom shelf
GAP = 0.12  # clear height of a compartment
SHELF_Z = np.array([FLOOR + SLAB + k * (GAP + SLAB) for k in range(3)], np.float32)  # shelf tops (0.02, 0.152, 0.284)
ROOF_Z = float(SHELF_Z[-1] + GAP)  # roof underside (0.404); roof top ROOF_Z + SLAB = 0.416
FRONT_X = HALF_DEPTH
BACK_X = -HALF_DEPTH + WALL  # inner face of the back wall
INNER_HALF_W = HALF_WIDTH - WALL  # 0.125
INNER_MID_X = 0.5 * (BACK_X + FRONT_X)  # 0.0075: middle of a shelf's depth
SAFE_MODEL_X = -0.18  # the safe body's model position (x); its planar joints offset it per episode
# Safe layout per episode: centre x, y and yaw ranges (the back corners stay inside SCENE_BOUNDS, 0.32 m)
SAFE_X = (-0.20, -0.17)
SAFE_Y = (-0.04, 0.04)
SAFE_YAW = 0.2

NOTES_HALF = (0.06, 0.03, 0.009)
NOTES_SPAWN_X = (FRONT_X + 0.12, FRONT_X + 0.20)  # put: notes on the table in front of the opening (safe frame)
NOTES_SPAWN_Y = 0.10
SHELF_JITTER = 0.008  # take: notes' centre offset on the shelf (m), each axis
SHELF_YAW_JITTER = 0.1

# Expert
FINGERTIP_CLEAR = 0.003  # fingertips this far above the notes' support when grasping
GRASP_DZ = FINGERTIP_BELOW_TCP + FINGERTIP_CLEAR  # TCP above the notes' bottom when grasping (0.013)
DROP_DZ = 0.004  # notes released with their bottom this far above the support
ENTRY_DZ = 0.038  # TCP above a shelf while moving in or out: fingertips 1 cm over the notes, palm 1.2 cm under the
# next shelf (palm top 0.108 above the shelf)
STAGE_X = FRONT_X + 0.08  # staging point in front of the opening (notes held along x clear the front by 2 cm)
TABLE_X = FRONT_X + 0.14  # take: where the notes go on the table (safe frame)
LIFT_DZ = 0.04  # put: lift the notes this far above the shelf's entry height (while turning them)
RETREAT_Z = 0.15

# Success regions
ON_SHELF_DZ = (0.004, 0.025)  # put: notes centre height above the shelf (resting: 0.009)
TABLE_Z = (0.004, 0.02)  # take: notes centre height (resting on the table: 0.009)
OUT_MARGIN = 0.02  # take: the notes' centre outside the safe's footprint grown by this much


class SafeScene(TaskEnv):
    """An open safe with three shelves and a stack of bank notes (see the module docstring)."""

    scene_name = "safe"
    num_variations = 3
    num_expert_keyframes = 7
    max_contact_points = 16

    def add_scene(self, b: S.SceneBuilder) -> None:
        steel, shelf_rgb, inside = (0.28, 0.30, 0.33, 1), (0.55, 0.57, 0.6, 1), (0.18, 0.19, 0.21, 1)
        wall_h = ROOF_Z + SLAB
        sx = (FRONT_X - BACK_X) / 2  # half depth of the shelves (inside)

        def part(name, half, pos, rgba):  # a colliding part that is also drawn (no collision twin: fewer geoms)
            return S.geom(name, "box", half, pos=pos, rgba=rgba, category=S.FIXTURE)

        shelf = {n: part(f"safe_shelf_{n}", (sx, INNER_HALF_W, SLAB / 2), (INNER_MID_X, 0, SHELF_Z[k] - SLAB / 2),
                         shelf_rgb) for k, n in enumerate(SHELVES)}
        walls = "\n".join([
            part("safe_back", (WALL / 2, HALF_WIDTH, wall_h / 2), (-HALF_DEPTH + WALL / 2, 0, wall_h / 2), inside),
            part("safe_left", (sx, WALL / 2, wall_h / 2), (INNER_MID_X, HALF_WIDTH - WALL / 2, wall_h / 2), steel),
            part("safe_right", (sx, WALL / 2, wall_h / 2), (INNER_MID_X, -HALF_WIDTH + WALL / 2, wall_h / 2), steel),
        ])
        roof = part("safe_roof", (sx, INNER_HALF_W, SLAB / 2), (INNER_MID_X, 0, ROOF_Z + SLAB / 2), steel)
        # Each group of parts sits on a child body (welded to the safe) so that contact excludes can pick it.
        b.add_body(
            f"""<body name="safe" pos="{SAFE_MODEL_X} 0 0">
            {planar_fixture_joints("safe")}
            <inertial pos="0 0 0.2" mass="8" diaginertia="0.15 0.15 0.1"/>
            {S.visual("safe_floor", "box", (sx, INNER_HALF_W, FLOOR / 2), pos=(INNER_MID_X, 0, FLOOR / 2), rgba=steel)}
            <body name="safe_base">{shelf["bottom"]}</body>
            <body name="safe_shelves">{shelf["middle"]}{shelf["top"]}</body>
            <body name="safe_roof">{roof}</body>
            <body name="safe_walls">{walls}</body>
            </body>"""
        )
        _, ny, nz = NOTES_HALF
        b.add_body(
            f"""<body name="notes" pos="0.1 0 {nz}"><freejoint name="notes_free"/>
            <inertial pos="0 0 0" mass="0.1" diaginertia="3.3e-5 1.23e-4 1.5e-4"/>
            {S.geom("notes", "box", NOTES_HALF, rgba=(0.42, 0.62, 0.38, 1), category=S.OBJECT, **GRIP_CONTACT)}
            {S.visual("notes_band", "box", (0.012, ny + 0.0005, nz + 0.0005), rgba=(0.93, 0.9, 0.8, 1))}
            </body>"""
        )
        # Pairs left out (cost; see the module docstring).
        for finger in ("finger_left_body", "finger_right_body"):
            b.exclude("safe_walls", finger)
            b.exclude("safe_roof", finger)
        b.exclude("safe_walls", "hand")
        b.exclude("safe_base", "hand")

    def __init__(self, config=None):
        super().__init__(config)
        self.safe_body = self.body_id("safe")
        self.notes_body = self.body_id("notes")
        self.notes_geom = self.geom_id("notes")

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return cls.template.format(shelf=SHELVES[variation])

    # --------------------------------------------------------------- layout
    def _safe_qpos(self, key):
        k_x, k_y, k_yaw = jax.random.split(key, 3)
        c = jnp.stack([jax.random.uniform(k_x, (), minval=SAFE_X[0], maxval=SAFE_X[1]),
                       jax.random.uniform(k_y, (), minval=SAFE_Y[0], maxval=SAFE_Y[1])])
        yaw = jax.random.uniform(k_yaw, (), minval=-SAFE_YAW, maxval=SAFE_YAW)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "safe_x", c[0] - SAFE_MODEL_X)
        qpos = self.set_joint(qpos, "safe_y", c[1])
        qpos = self.set_joint(qpos, "safe_yaw", yaw)
        return qpos, c, yaw

    @abc.abstractmethod
    def notes_start(self, key, variation, c, yaw) -> tuple[jax.Array, jax.Array]:
        """The notes' starting centre (3,) and yaw () for a safe at centre ``c`` (2,), yaw ``yaw``."""

    def sample_layout(self, key, variation):
        k_safe, k_notes = jax.random.split(key)
        variation = jnp.asarray(variation, jnp.int32)
        qpos, c, yaw = self._safe_qpos(k_safe)
        pos, n_yaw = self.notes_start(k_notes, variation, c, yaw)
        qpos = self.set_free(qpos, "notes", pos, n_yaw)
        return qpos, {"target": variation}

    # --------------------------------------------------------------- state helpers
    def safe_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Safe footprint centre (2,) and yaw ()."""
        return state.data.xpos[self.safe_body, :2], quat_yaw(state.data.xquat[self.safe_body])

    def notes_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Notes centre (3,) and yaw ()."""
        return state.data.xpos[self.notes_body], quat_yaw(state.data.xquat[self.notes_body])

    def shelf_of(self, state: State, variation) -> jax.Array:
        return state.info["target"] if variation is None else jnp.asarray(variation, jnp.int32)

    def nothing_grasped(self, state: State) -> jax.Array:
        return ~self.is_grasped(state, self.notes_geom)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.nothing_grasped(state)


def _row(xy, z, yaw, open_, ignore=False):
    return (jnp.array([xy[0], xy[1], z]), yaw, open_, ignore)


class PutMoneyInSafe(SafeScene):
    """``put_money_in_safe``: "put the money away in the safe on the {bottom|middle|top} shelf". The notes start on
    the table in front of the safe's opening.

    Success: the notes' centre over the named shelf's inside footprint (safe frame: local x in [-0.0675, 0.0825] m,
    |local y| <= 0.125 m), 4-25 mm above the shelf's top (resting on it: 9 mm), and nothing grasped.
    Expert (7 keyframes): above the notes (open); grasp across their width (fingertips 3 mm above the table);
    lift to 4 cm above the shelf's entry height, turning the notes' long side to the safe's depth; to the staging
    point 8 cm in front of the opening at the entry height (TCP 3.8 cm above the shelf); straight in over the
    shelf's middle; lower and release 4 mm above the shelf; straight back out to the staging point.
    """

    name = "put_money_in_safe"
    template = "put the money away in the safe on the {shelf} shelf"

    def notes_start(self, key, variation, c, yaw):
        k_xy, k_yaw = jax.random.split(key)
        loc = jax.random.uniform(k_xy, (2,), minval=jnp.array([NOTES_SPAWN_X[0], -NOTES_SPAWN_Y]),
                                 maxval=jnp.array([NOTES_SPAWN_X[1], NOTES_SPAWN_Y]))
        xy = to_world(loc, c, yaw)
        return jnp.array([xy[0], xy[1], NOTES_HALF[2]]), jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)

    def in_target_region(self, state: State) -> jax.Array:
        c, yaw = self.safe_pose(state)
        p, _ = self.notes_pose(state)
        z = jnp.asarray(SHELF_Z)[state.info["target"]]
        mid = to_world(jnp.array([INNER_MID_X, 0.0]), c, yaw)
        half = ((FRONT_X - BACK_X) / 2, INNER_HALF_W)
        return in_box(p, mid, yaw, half, (z + ON_SHELF_DZ[0], z + ON_SHELF_DZ[1]))

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        shelf_z = jnp.asarray(SHELF_Z)[self.shelf_of(state, variation)]
        c, s_yaw = self.safe_pose(state)
        p, n_yaw = self.notes_pose(state)
        g_yaw = fold_yaw(n_yaw)  # TCP x along the notes' long side: the fingers close across their width
        a_yaw = g_yaw + fold_yaw(s_yaw - g_yaw)  # TCP x along the safe's depth (the smaller turn)
        grasp_z = p[2] - NOTES_HALF[2] + GRASP_DZ
        entry = shelf_z + ENTRY_DZ
        stage = to_world(jnp.array([STAGE_X, 0.0]), c, s_yaw)
        spot = to_world(jnp.array([INNER_MID_X, 0.0]), c, s_yaw)
        return keyframes([
            _row(p, grasp_z + APPROACH_DZ, g_yaw, True),  # pre-grasp
            _row(p, grasp_z, g_yaw, False, True),  # grasp
            _row(p, entry + LIFT_DZ, a_yaw, False),  # lift, turning the notes square to the safe
            _row(stage, entry, a_yaw, False),  # in front of the opening
            _row(spot, entry, a_yaw, False),  # straight in
            _row(spot, shelf_z + GRASP_DZ + DROP_DZ, a_yaw, True, True),  # lower and release
            _row(stage, entry, a_yaw, True),  # straight back out
        ])


class TakeMoneyOutSafe(SafeScene):
    """``take_money_out_safe``: "take the money out of the {bottom|middle|top} shelf and place it on the table".
    The notes start on the named shelf.

    Success: the notes' centre outside the safe's footprint grown by 2 cm (safe frame: |local x| > 0.1025 m or
    |local y| > 0.16 m), inside SCENE_BOUNDS' x-y square, 4-20 mm above the table (resting on it: 9 mm), and nothing
    grasped.
    Expert (7 keyframes): the staging point 8 cm in front of the opening (in line with the notes, gripper yawed
    along them) at the named shelf's entry height (TCP 3.8 cm above it); straight in over the notes; lower and grasp
    (fingertips 3 mm above the shelf); lift back to the entry height; straight out to the staging point; down to
    the table 14 cm in front of the opening and release 4 mm above it; retreat up to 0.15 m. The expert of another
    shelf reaches into that (empty) compartment and grasps nothing.
    """

    name = "take_money_out_safe"
    template = "take the money out of the {shelf} shelf and place it on the table"

    def notes_start(self, key, variation, c, yaw):
        k_xy, k_yaw = jax.random.split(key)
        loc = jnp.array([INNER_MID_X, 0.0]) + jax.random.uniform(k_xy, (2,), minval=-SHELF_JITTER, maxval=SHELF_JITTER)
        xy = to_world(loc, c, yaw)
        z = jnp.asarray(SHELF_Z)[variation] + NOTES_HALF[2]
        n_yaw = yaw + jax.random.uniform(k_yaw, (), minval=-SHELF_YAW_JITTER, maxval=SHELF_YAW_JITTER)
        return jnp.array([xy[0], xy[1], z]), n_yaw

    def in_target_region(self, state: State) -> jax.Array:
        c, yaw = self.safe_pose(state)
        p, _ = self.notes_pose(state)
        loc = to_local(p[:2], c, yaw)
        inside = (jnp.abs(loc[0]) <= HALF_DEPTH + OUT_MARGIN) & (jnp.abs(loc[1]) <= HALF_WIDTH + OUT_MARGIN)
        lim = workspace.SCENE_BOUNDS[3]
        on_table = (p[2] >= TABLE_Z[0]) & (p[2] <= TABLE_Z[1]) & jnp.all(jnp.abs(p[:2]) <= lim)
        return on_table & ~inside

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        shelf_z = jnp.asarray(SHELF_Z)[self.shelf_of(state, variation)]
        c, s_yaw = self.safe_pose(state)
        p, n_yaw = self.notes_pose(state)
        g_yaw = fold_yaw(n_yaw)
        loc = to_local(p[:2], c, s_yaw)
        entry = shelf_z + ENTRY_DZ
        stage = to_world(jnp.array([STAGE_X, loc[1]]), c, s_yaw)
        spot = to_world(jnp.array([TABLE_X, loc[1]]), c, s_yaw)
        grasp_z = shelf_z + GRASP_DZ
        return keyframes([
            _row(stage, entry, g_yaw, True),  # in front of the opening
            _row(p, entry, g_yaw, True),  # straight in over the notes
            _row(p, grasp_z, g_yaw, False, True),  # grasp
            _row(p, entry, g_yaw, False),  # lift off the shelf
            _row(stage, entry, g_yaw, False),  # straight out
            _row(spot, GRASP_DZ + DROP_DZ, g_yaw, True, True),  # down to the table and release
            _row(spot, RETREAT_Z, g_yaw, True),  # retreat
        ])
