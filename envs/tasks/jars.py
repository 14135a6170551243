"""The jars scene and its two tasks, ``close_jar`` and ``open_jar`` (RLBench namesakes, re-implemented).

Scene (one MJCF for both tasks, so their compiled physics is the same program):
- two jars: fixtures on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), 7 cm tall, 5.2 cm wide; a
  visual cylinder in the jar's colour over a square collision box (half width 2.15 cm: its flats lie 4.5 mm
  inside the visual surface, its corners 4.4 mm outside);
- two lids: free bodies (50 g), 6 cm wide and 2.4 cm thick, a grey visual cylinder over a square collision
  box (half width 2.65 cm; flats 3.5 mm inside, corners 7.5 mm outside the visual rim).
MJX-JAX cannot collide cylinders with boxes, and convex meshes (8-sided prisms) cost about twice as much per
pair as boxes on CPU (measured), so every colliding part here is a box: all pairs are box-box or plane-box.
Colliding pairs: lids vs table, lids vs jars, lids vs gripper (palm, 2 pads), jars vs pads, gripper vs table
(19 pairs; ``len(scene.colliding_pairs(env.mj_model))``). Excluded: jar vs palm and lid vs lid (see
``add_scene``).

Variations: the 20 RLBench colours (``envs.tasks.layout.COLOURS``) of the target jar, for both tasks. (The GEM3D paper's
table lists 80 variations for open_jar; RLBench's open_jar has 20 colour variations and so does ours.) The
target jar (index 0 or 1) is drawn per episode; the other jar gets a random distractor colour different from
the target's. Colours live in ``state.info`` (``rgb`` (2, 3), ``colour_idx`` (2,), ``target`` ()) and reach the
renderer through ``geom_rgba(state)``.

Lid twist: simplified away. There is no thread: a lid rests on its jar's flat top, held by friction and
gravity only, and it is put on or lifted off without a turn. The success checks still demand the honest end
state (a lid seated flat and centred on the target jar; the target jar's lid lying on the table away from
it), and nothing grasped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import pick_and_place
from envs.tasks.grasp import SQUARE_OFFSET_PENALTY, best_yaw, square_grasp_yaws
from envs.tasks.layout import COLOUR_NAMES, COLOUR_RGB, SPAWN_HALF, sample_separated, tilt_cos
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

JAR_R = 0.026  # jar radius (visual cylinder)
JAR_BOX = 0.0215  # half width of the jar's square collision box
LID_BOX = 0.0265  # half width of the lid's square collision box
JAR_CORNER = JAR_BOX * 2**0.5  # obstacle radii (m) for gripper clearance
LID_CORNER = LID_BOX * 2**0.5
JAR_H = 0.07  # jar height (m)
LID_R = 0.030  # lid radius
LID_HALF = 0.012  # lid half thickness
LID_MASS = 0.05  # kg
SEAT_Z = JAR_H + LID_HALF  # lid centre height when seated on a jar
REST_Z = LID_HALF  # lid centre height when lying on the table
LIFT_Z = 0.20  # TCP height for carrying a lid (lid bottom ~0.17 m: clear of every jar)
GRASP_DZ = 0.004  # TCP above the lid centre when grasping (fingertips 6 mm below the lid's centre line)
DROP_DZ = 0.006  # lids are released this far above their resting height

# Success regions (documented in the task docstrings).
CLOSE_RADIUS = 0.015  # lid centre within 1.5 cm of the target jar's axis
CLOSE_DZ = (-0.008, 0.012)  # lid centre height within SEAT_Z + [-8 mm, +12 mm]
CLOSE_TILT_COS = float(np.cos(np.deg2rad(15.0)))  # lid axis within 15 deg of vertical
OPEN_MIN_DIST = 0.07  # target lid centre at least 7 cm from the target jar's axis (lid off the jar) ...
OPEN_MAX_Z = 0.03  # ... and lying on the table (centre below 3 cm)


class JarsScene(TaskEnv):
    """Two coloured jars and two lids (see the module docstring)."""

    scene_name = "jars"
    num_variations = 20
    max_contact_points = 20  # 4 touching box pairs x 4 MJX contacts, plus headroom (see TaskEnv)
    max_geom_pairs = 6  # jars and lids are small (bounding spheres <= 4.6 cm): at most 4 pairs touch at once
    lids_on_jars = False  # layout: close_jar puts the lids on the table, open_jar on the jars

    # --------------------------------------------------------------- scene
    def add_scene(self, b: S.SceneBuilder) -> None:
        for i in range(2):
            b.add_body(
                f"""<body name="jar{i}" pos="0 0 {JAR_H / 2}">
                {planar_fixture_joints(f"jar{i}")}
                <inertial pos="0 0 0" mass="0.5" diaginertia="0.0003 0.0003 0.0002"/>
                {S.visual(f"jar{i}_vis", "cylinder", (JAR_R, JAR_H / 2), rgba=(0.8, 0.1, 0.1, 1))}
                {S.visual(f"jar{i}_neck", "cylinder", (JAR_R * 0.8, 0.003), pos=(0, 0, JAR_H / 2 - 0.0025),
                          rgba=(0.85, 0.85, 0.85, 1))}
                {S.collision_twin(f"jar{i}_col", "box", (JAR_BOX, JAR_BOX, JAR_H / 2), category=S.FIXTURE)}
                </body>"""
            )
        lid_inertia = f"{LID_MASS * 3e-4:.3g} {LID_MASS * 3e-4:.3g} {LID_MASS * 5e-4:.3g}"
        for i in range(2):
            b.add_body(
                f"""<body name="lid{i}" pos="{0.1 * i} 0.25 {REST_Z}"><freejoint name="lid{i}_free"/>
                <inertial pos="0 0 0" mass="{LID_MASS}" diaginertia="{lid_inertia}"/>
                {S.visual(f"lid{i}_vis", "cylinder", (LID_R, LID_HALF), rgba=(0.62, 0.64, 0.68, 1))}
                {S.visual(f"lid{i}_knob", "cylinder", (LID_R * 0.45, 0.002), pos=(0, 0, LID_HALF - 0.0015),
                          rgba=(0.45, 0.46, 0.5, 1))}
                {S.collision_twin(f"lid{i}_col", "box", (LID_BOX, LID_BOX, LID_HALF), category=S.OBJECT,
                                  **GRIP_CONTACT)}
                </body>"""
            )
        # Pairs left out (cost, see TaskEnv.max_contact_points): a jar and the palm (the pads, 4 cm longer, meet a
        # jar first unless they straddle it), and the two lids (they never meet in these tasks' layouts).
        for i in range(2):
            b.exclude(f"jar{i}", "hand")
        b.exclude("lid0", "lid1")

    def __init__(self, config=None):
        super().__init__(config)
        self.lid_geoms = np.array([self.geom_id(f"lid{i}_col") for i in range(2)])
        self.jar_vis = np.array([self.geom_id(f"jar{i}_vis") for i in range(2)])
        self.jar_bodies = np.array([self.body_id(f"jar{i}") for i in range(2)])
        self.lid_bodies = np.array([self.body_id(f"lid{i}") for i in range(2)])

    # --------------------------------------------------------------- language
    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return cls.template.format(colour=COLOUR_NAMES[variation])

    # --------------------------------------------------------------- layout
    def sample_layout(self, key, variation):
        k_t, k_d, k_xy, k_yaw = jax.random.split(key, 4)
        variation = jnp.asarray(variation, jnp.int32)
        target = jax.random.randint(k_t, (), 0, 2)
        # distractor colour: uniform over the 19 others
        d = jax.random.randint(k_d, (), 0, 19)
        distractor = jnp.where(d >= variation, d + 1, d)
        colour_idx = jnp.where(target == 0, jnp.stack([variation, distractor]), jnp.stack([distractor, variation]))
        rgb = jnp.asarray(COLOUR_RGB)[colour_idx]
        yaws = jax.random.uniform(k_yaw, (4,), minval=-jnp.pi, maxval=jnp.pi)
        lim = SPAWN_HALF - 0.03
        if self.lids_on_jars:
            xy = sample_separated(k_xy, 2, (-lim, -lim), (lim, lim), 0.16)
            lid_xy = xy
        else:
            md = np.array(
                [[0, 0.13, 0.13, 0.13], [0.13, 0, 0.13, 0.13], [0.13, 0.13, 0, 0.10], [0.13, 0.13, 0.10, 0]],
                np.float32,
            )
            pts = sample_separated(k_xy, 4, (-lim, -lim), (lim, lim), md)
            xy, lid_xy = pts[:2], pts[2:]
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        for i in range(2):
            qpos = self.set_joint(qpos, f"jar{i}_x", xy[i, 0])
            qpos = self.set_joint(qpos, f"jar{i}_y", xy[i, 1])
            qpos = self.set_joint(qpos, f"jar{i}_yaw", yaws[i])
            z = SEAT_Z if self.lids_on_jars else REST_Z
            qpos = self.set_free(qpos, f"lid{i}", jnp.array([lid_xy[i, 0], lid_xy[i, 1], z]), yaws[2 + i])
        info = {"target": target.astype(jnp.int32), "colour_idx": colour_idx.astype(jnp.int32), "rgb": rgb}
        return qpos, info

    def geom_rgba(self, state: State) -> jax.Array:
        """(ngeom, 4): the model's colours with each jar in its episode colour (``state.info['rgb']``)."""
        return super().geom_rgba(state).at[self.jar_vis, :3].set(state.info["rgb"])

    # --------------------------------------------------------------- state helpers
    def jar_xy(self, state: State) -> jax.Array:
        """(2, 2) jar axis positions (m)."""
        return state.data.xpos[self.jar_bodies, :2]

    def lid_pos(self, state: State) -> jax.Array:
        """(2, 3) lid centres (m)."""
        return state.data.xpos[self.lid_bodies]

    def target_jar(self, state: State, variation: jax.Array | None) -> jax.Array:
        """Index of the jar the expert aims at: the jar coloured ``variation``; for a variation that is not the
        state's, the other (wrong) jar."""
        t = state.info["target"]
        if variation is None:
            return t
        return jnp.where(jnp.asarray(variation) == state.variation, t, 1 - t)

    def nothing_grasped(self, state: State) -> jax.Array:
        return ~self.is_grasped(state, self.lid_geoms)


class CloseJar(JarsScene):
    """``close_jar``: "close the <colour> jar". Both jars stand open; both lids lie on the table.

    Success: some lid's centre within 1.5 cm of the target jar's axis, at height SEAT_Z + [-8, +12] mm (seated
    on the rim), its axis within 15 deg of vertical, and nothing grasped.
    Expert (6 keyframes): above the lid nearer the target jar (yaw chosen so the open gripper's palm and pads
    clear the jars), grasp (close), lift to 0.2 m, over the target jar, lower and release 6 mm above the seat,
    retreat straight up.
    """

    name = "close_jar"
    template = "close the {colour} jar"
    lids_on_jars = False
    num_expert_keyframes = 6

    def in_target_region(self, state: State) -> jax.Array:
        t = state.info["target"]
        jar = self.jar_xy(state)[t]
        lids = self.lid_pos(state)
        tilt = jnp.stack([tilt_cos(state.data.xmat[b]) for b in self.lid_bodies])
        near = jnp.linalg.norm(lids[:, :2] - jar, axis=-1) <= CLOSE_RADIUS
        height = (lids[:, 2] >= SEAT_Z + CLOSE_DZ[0]) & (lids[:, 2] <= SEAT_Z + CLOSE_DZ[1])
        return jnp.any(near & height & (tilt >= CLOSE_TILT_COS))

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.nothing_grasped(state)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        t = self.target_jar(state, variation)
        jars = self.jar_xy(state)
        lids = self.lid_pos(state)
        d = jnp.linalg.norm(lids[:, :2] - jars[t], axis=-1)
        li = jnp.argmin(d)
        lid = lids[li]
        grasp_z = lid[2] + GRASP_DZ
        # obstacles for the grasp: both jars (tall) and the other lid (low)
        obs_xy = jnp.concatenate([jars, lids[1 - li][None, :2]], 0)
        obs_r = jnp.array([JAR_CORNER, JAR_CORNER, LID_CORNER])
        obs_top = jnp.array([JAR_H, JAR_H, 2 * LID_HALF])
        cands = square_grasp_yaws(quat_yaw(state.data.xquat[self.lid_bodies][li]))
        yaw, _ = best_yaw(lid[:2], grasp_z, obs_xy, obs_r, obs_top, cands, penalty=SQUARE_OFFSET_PENALTY)
        place_z = SEAT_Z + GRASP_DZ + DROP_DZ  # over the target jar, released just above the seat
        return pick_and_place(lid[:2], grasp_z, yaw, jars[t], place_z, yaw, lift_z=LIFT_Z)


class OpenJar(JarsScene):
    """``open_jar``: "open the <colour> jar". Both jars are closed (lid i on jar i).

    Success: the target jar's lid centre at least 7 cm (horizontally) from the target jar's axis and below 3 cm
    (lying on the table), and nothing grasped.
    Expert (6 keyframes): above the target lid, grasp (close), lift to 0.2 m, over a free spot on the table
    13-16 cm from the target jar (the spot and yaw that keep the open gripper clearest of both jars), lower and
    release 6 mm above the table, retreat straight up.
    """

    name = "open_jar"
    template = "open the {colour} jar"
    lids_on_jars = True
    num_expert_keyframes = 6

    def in_target_region(self, state: State) -> jax.Array:
        t = state.info["target"]
        jar = self.jar_xy(state)[t]
        lid = self.lid_pos(state)[t]
        return (jnp.linalg.norm(lid[:2] - jar) >= OPEN_MIN_DIST) & (lid[2] <= OPEN_MAX_Z)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.nothing_grasped(state)

    def place_spot(self, state: State, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A free table spot (2,) for the lid of jar ``t`` and the gripper yaw to put it there."""
        jars = self.jar_xy(state)
        ang = jnp.arange(16) * (2 * jnp.pi / 16)
        rad = jnp.array([0.13, 0.16])
        dirs = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # (16, 2)
        spots = (jars[t][None, None] + rad[:, None, None] * dirs[None]).reshape(-1, 2)  # (32, 2)
        tcp_z = REST_Z + GRASP_DZ + DROP_DZ
        obs_r = jnp.array([JAR_CORNER, LID_CORNER])
        obs_xy = jnp.stack([jars[t], jars[1 - t]])
        obs_top = jnp.array([JAR_H, SEAT_Z + LID_HALF])
        yaws, clear = jax.vmap(lambda p: best_yaw(p, tcp_z, obs_xy, obs_r, obs_top))(spots)
        inside = jnp.all(jnp.abs(spots) <= SPAWN_HALF + 0.04, -1)
        score = jnp.where(inside, jnp.minimum(clear, 0.05), -1.0) - 0.01 * jnp.linalg.norm(spots, axis=-1)
        i = jnp.argmax(score)
        return spots[i], yaws[i]

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        t = self.target_jar(state, variation)
        lid = self.lid_pos(state)[t]
        grasp_z = lid[2] + GRASP_DZ
        jars = self.jar_xy(state)
        lid_yaw = quat_yaw(state.data.xquat[self.lid_bodies][t])
        yaw, _ = best_yaw(
            lid[:2], grasp_z, jars[1 - t][None], jnp.array([LID_CORNER]), jnp.array([SEAT_Z + LID_HALF]),
            square_grasp_yaws(lid_yaw), penalty=SQUARE_OFFSET_PENALTY,
        )
        spot, yaw2 = self.place_spot(state, t)
        place_z = REST_Z + GRASP_DZ + DROP_DZ  # over the free spot, released just above the table
        return pick_and_place(lid[:2], grasp_z, yaw, spot, place_z, yaw2, lift_z=LIFT_Z)
