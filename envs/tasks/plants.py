"""The plants scene and its task ``water_plants`` (RLBench's "water plant", re-implemented).

Scene:
- a potted plant: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``); a terracotta pot
  (visual cylinder, radius 5 cm, 8 cm tall, over a square collision box of half width 4.5 cm) with a soil disc, a
  stem and five leaves drawn on top (visual only: a gripper or can passing through a leaf feels nothing);
- a watering can: a free body (100 g; no water is simulated, so it is an empty can) in the can frame x forward
  (the spout's side), y left, z up, origin at the centre of its body:
  - ``can_body``: a box 8 x 7 x 7 cm (half extents ``BODY_HALF``) standing on the table;
  - ``can_handle``: a bridge handle across the top, a box 2.4 cm thick (along x), 6 cm long (along y) and 3 cm
    tall (``HANDLE_HALF``), grasped top-down with the fingers closing along the can's x (front to back);
  - ``can_spout``: a capsule (radius 8 mm) from the body's front face up and forward to the tip ``SPOUT_TIP``
    (10 cm ahead of the body's centre, 4.5 cm above it), with a rose (visual sphere) at the tip.
  The handle collides with the gripper only and the spout with the table and the pot only (their contype /
  conaffinity bits), which keeps the pair count down.
Colliding pairs: can body vs table, pot, palm, 2 pads; handle vs palm, 2 pads; spout vs table, pot; pot vs palm,
2 pads; gripper vs table (16), all box-box, box-plane, capsule-box or capsule-plane.

One variation, "water plant". Can and pot spawn at random positions (centres at least 22 cm apart, within
|x|, |y| <= 0.18 m for the can and 0.13 m for the pot) and random yaws; ``state.info``: ``target`` () zeros and
``poured`` () bool (see below).

Success. No fluid is simulated; the pour is judged from the can's pose. ``poured(state)``: the spout's tip within
4 cm (horizontally) of the pot's axis and above the pot's rim (z > 8 cm) while the can is tilted >= 45 deg from
upright (its z axis against world z). ``success``: the can poured at some keyframe of the episode
(``state.info['poured']``) and stands upright (within 20 deg) in the final state. Nothing-grasped is not part of it
(the pour is what RLBench detects, and the can need not be let go for it).
The history: ``after_keyframe`` (called by ``TabletopEnv.execute`` on the settled state of every keyframe, and by
the CPU reference ``envs.cpu_reference.run_keyframes`` after every keyframe) ORs ``poured`` into
``info['poured']`` (reset: False), so every caller that runs keyframes (collection, evaluation, the expert-success
measurement) records the pour.

Expert (9 keyframes): above the handle (gripper x along the handle, so the pads close across it), grasp, lift to
0.22 m, carry (same yaw) to where the tip of the spout, once the can is tilted, is over the pot's axis, tilt by
60 deg about the can's y axis (the gripper's x axis: the pads' normal forces, not friction alone, resist the
can's weight then), tilt back upright, carry back above the start spot, lower and release 6 mm above the table,
retreat straight up. The tilt is a rotation about a horizontal world axis through the TCP composed onto the
top-down grasp orientation (a non-top-down keyframe).

Choices where RLBench and the paper are silent: the can's shape and size, its mass (100 g: held by friction and
the pads' normal couple; a full can would slip), the handle across the top (a side handle would need a side
grasp), the 60 deg pour, the pot's size, and putting the can back where it stood.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import APPROACH_DZ, clip_to_bounds
from envs.tasks.grasp import fold_yaw
from envs.tasks.layout import sample_separated, tilt_cos
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import axis_angle_quat, quat_multiply, quat_yaw, top_down_quat

# pot (fixture)
POT_R = 0.05  # visual radius (m)
POT_H = 0.08  # pot height (rim at z = POT_H)
POT_BOX = 0.045  # half width of the square collision box
# can (free body), can frame: x forward (spout), y left, z up, origin at the body's centre
BODY_HALF = (0.04, 0.035, 0.035)
HANDLE_HALF = (0.012, 0.03, 0.015)
HANDLE_Z = BODY_HALF[2] + HANDLE_HALF[2]  # handle centre above the body centre
SPOUT_BASE = np.array([0.03, 0.0, -0.01])
SPOUT_TIP = np.array([0.10, 0.0, 0.045])  # the point ``poured`` tests (can frame)
SPOUT_R = 0.008
CAN_MASS = 0.1
REST_Z = BODY_HALF[2]  # can centre height standing on the table

GRASP_DZ = BODY_HALF[2] + 0.017  # TCP above the can's centre at the grasp (fingertips 7 mm above the body top)
LIFT_Z = 0.22  # TCP height for carrying
POUR_TILT = np.deg2rad(60.0)  # expert's tilt
POUR_TIP_Z = POT_H + 0.035  # expert's spout tip height at the pour
DROP_DZ = 0.006

# success
POUR_RADIUS = 0.04
POUR_MIN_TILT_COS = float(np.cos(np.deg2rad(45.0)))
UPRIGHT_COS = float(np.cos(np.deg2rad(20.0)))


def _tilted_offset(p: np.ndarray, angle: float) -> np.ndarray:
    """A can-frame offset (3,) after a rotation by ``angle`` about the can's y axis (x dips towards -z)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * p[0] + s * p[2], p[1], -s * p[0] + c * p[2]])


# The spout tip relative to the TCP (can frame, heading-aligned) once the held can is tilted by POUR_TILT.
TIP_FROM_TCP = _tilted_offset(SPOUT_TIP - np.array([0.0, 0.0, GRASP_DZ]), POUR_TILT)


def _capsule_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, wxyz quat (z onto a->b, a rotation about y) and half length of a capsule from a to b (in the x-z
    plane)."""
    d = b - a
    ang = np.arctan2(d[0], d[2])
    return (a + b) / 2, np.array([np.cos(ang / 2), 0.0, np.sin(ang / 2), 0.0]), float(np.linalg.norm(d) / 2)


class PlantsScene(TaskEnv):
    scene_name = "plants"

    def add_scene(self, b: S.SceneBuilder) -> None:
        terracotta, leaf = (0.72, 0.36, 0.22, 1), (0.2, 0.55, 0.18, 1)
        leaves = []
        for k in range(5):
            a = 2 * np.pi * k / 5
            c, s = np.cos(a), np.sin(a)
            r = 0.022
            q = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])  # yaw a: leaf's long side along (c, s)
            leaves.append(S.visual(f"plant_leaf{k}", "box", (0.022, 0.009, 0.002), pos=(r * c, r * s, POT_H + 0.05
                                   + 0.008 * (k % 2)), quat=q, rgba=leaf))
        b.add_body(
            f"""<body name="pot" pos="0 0 0">
            {planar_fixture_joints("pot")}
            <inertial pos="0 0 0.04" mass="1" diaginertia="0.003 0.003 0.003"/>
            {S.visual("pot_vis", "cylinder", (POT_R, POT_H / 2), pos=(0, 0, POT_H / 2), rgba=terracotta)}
            {S.visual("pot_soil", "cylinder", (POT_R - 0.006, 0.001), pos=(0, 0, POT_H - 0.004),
                      rgba=(0.25, 0.17, 0.1, 1))}
            {S.visual("plant_stem", "capsule", (0.004, 0.022), pos=(0, 0, POT_H + 0.02), rgba=leaf)}
            {chr(10).join(leaves)}
            {S.collision_twin("pot_col", "box", (POT_BOX, POT_BOX, POT_H / 2), pos=(0, 0, POT_H / 2),
                              category=S.FIXTURE)}
            </body>"""
        )
        green, dark = (0.15, 0.5, 0.45, 1), (0.1, 0.32, 0.3, 1)
        sp, sq, sh = _capsule_pose(SPOUT_BASE, SPOUT_TIP)
        iner = CAN_MASS * np.array([0.0008, 0.0009, 0.0009])
        b.add_body(
            f"""<body name="can" pos="0 0.2 {REST_Z}"><freejoint name="can_free"/>
            <inertial pos="0 0 0" mass="{CAN_MASS}" diaginertia="{S._fmt(iner)}"/>
            {S.geom("can_body", "box", BODY_HALF, rgba=green, category=S.OBJECT)}
            {S.geom("can_handle", "box", HANDLE_HALF, pos=(0, 0, HANDLE_Z), rgba=dark, category=S.OBJECT,
                    collide_with=S.GRIPPER, **GRIP_CONTACT)}
            {S.geom("can_spout", "capsule", (SPOUT_R, sh), pos=sp, quat=sq, rgba=green, category=0,
                    collide_with=S.TABLE | S.FIXTURE)}
            {S.visual("can_rose", "sphere", (0.012,), pos=SPOUT_TIP, rgba=dark)}
            </body>"""
        )

    def __init__(self, config=None):
        super().__init__(config)
        self.can_body = self.body_id("can")
        self.pot_body = self.body_id("pot")
        self.can_geoms = np.array([self.geom_id(g) for g in ("can_body", "can_handle", "can_spout")])

    def sample_layout(self, key, variation):
        k_xy, k_yaw = jax.random.split(key)
        pot = jax.random.uniform(k_xy, (2,), minval=-0.13, maxval=0.13)
        can = sample_separated(jax.random.fold_in(k_xy, 1), 1, (-0.18, -0.18), (0.18, 0.18), 0.0, fixed=pot[None],
                               fixed_dist=0.22)[0]
        yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "pot_x", pot[0])
        qpos = self.set_joint(qpos, "pot_y", pot[1])
        qpos = self.set_joint(qpos, "pot_yaw", yaw[0])
        qpos = self.set_free(qpos, "can", jnp.array([can[0], can[1], REST_Z]), yaw[1])
        return qpos, {"target": jnp.zeros((), jnp.int32), "poured": jnp.zeros((), bool)}

    # --------------------------------------------------------------- state helpers
    def spout_tip(self, state: State) -> jax.Array:
        """(3,) world position of the spout's tip."""
        return self._tip(state.data.xpos, state.data.xmat)

    def _tip(self, xpos, xmat) -> jax.Array:
        R = jnp.reshape(jnp.asarray(xmat)[self.can_body], (3, 3))
        return jnp.asarray(xpos)[self.can_body] + R @ jnp.asarray(SPOUT_TIP, jnp.float32)

    def can_tilt_cos(self, state: State) -> jax.Array:
        """Cosine of the can's tilt from upright."""
        return tilt_cos(state.data.xmat[self.can_body])

    def pour_check(self, xpos: jax.Array, xmat: jax.Array) -> jax.Array:
        """``poured`` from body positions (nbody, 3) and rotation matrices (nbody, 9) or (nbody, 3, 3) (MJX data
        or a CPU MjData's ``xpos`` / ``xmat``)."""
        tip = self._tip(xpos, xmat)
        pot = jnp.asarray(xpos)[self.pot_body]
        near = jnp.linalg.norm(tip[:2] - pot[:2]) <= POUR_RADIUS
        return near & (tip[2] > POT_H) & (tilt_cos(jnp.asarray(xmat)[self.can_body]) <= POUR_MIN_TILT_COS)

    def poured(self, state: State) -> jax.Array:
        """() bool: the can pours into the pot in ``state`` (spout tip within 4 cm of the pot's axis and above its
        rim, the can tilted >= 45 deg): the per-keyframe check that ``after_keyframe`` records in ``info['poured']``."""
        return self.pour_check(state.data.xpos, state.data.xmat)

    def upright(self, state: State) -> jax.Array:
        return self.can_tilt_cos(state) >= UPRIGHT_COS

    def after_keyframe(self, state: State) -> State:
        """``state`` with ``poured(state)`` ORed into ``info['poured']`` (``TabletopEnv.execute`` calls it on the
        settled state of every keyframe; so does the CPU reference)."""
        info = dict(state.info)
        info["poured"] = info["poured"] | self.poured(state)
        return state.replace(info=info)


class WaterPlants(PlantsScene):
    """``water_plants``: "water plant" (see the module docstring)."""

    name = "water_plants"
    num_variations = 1
    num_expert_keyframes = 9

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return "water plant"

    def in_target_region(self, state: State) -> jax.Array:
        return state.info["poured"] & self.upright(state)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        can = state.data.xpos[self.can_body]
        heading = quat_yaw(state.data.xquat[self.can_body])  # the spout's direction in the table plane
        g_yaw = fold_yaw(heading + jnp.pi / 2)  # TCP x along the handle (the can's y): pads close along its x
        q_grip = top_down_quat(g_yaw)
        fwd = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
        left = jnp.stack([-jnp.sin(heading), jnp.cos(heading), 0.0])  # the can's y axis: the tilt axis
        q_pour = quat_multiply(axis_angle_quat(left, jnp.asarray(POUR_TILT, jnp.float32)), q_grip)
        pot = state.data.xpos[self.pot_body, :2]
        grasp = jnp.array([can[0], can[1], can[2] + GRASP_DZ])
        pour_xy = pot - float(TIP_FROM_TCP[0]) * fwd
        pour = jnp.concatenate([pour_xy, jnp.array([POUR_TIP_Z - TIP_FROM_TCP[2]])])
        up = lambda p, z: jnp.array([p[0], p[1], z])  # noqa: E731
        rows = [
            (up(grasp, grasp[2] + APPROACH_DZ), q_grip, True, False),  # pre-grasp over the handle
            (grasp, q_grip, False, True),  # grasp the handle
            (up(grasp, LIFT_Z), q_grip, False, False),  # lift
            (pour, q_grip, False, False),  # carry: the tilted spout will be over the pot
            (pour, q_pour, False, False),  # tilt 60 deg: pour
            (pour, q_grip, False, False),  # tilt back upright
            (up(grasp, LIFT_Z), q_grip, False, False),  # carry back over the start spot
            (grasp + jnp.array([0.0, 0.0, DROP_DZ]), q_grip, True, True),  # put down and release
            (up(grasp, grasp[2] + APPROACH_DZ), q_grip, True, False),  # retreat
        ]
        return KeyframeAction.create(
            pos=clip_to_bounds(jnp.stack([r[0] for r in rows])),
            quat=jnp.stack([r[1] for r in rows]),
            gripper_open=jnp.array([r[2] for r in rows]),
            ignore_collisions=jnp.array([r[3] for r in rows]),
        )
