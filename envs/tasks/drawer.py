"""The drawer scene and its task ``open_drawer`` (RLBench namesake, re-implemented).

Scene: a chest of three drawers, a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``,
damping ``CAB_DAMPING`` = 10^4: a 1 N pull moves it by 0.1 mm/s). Cabinet frame: origin on the table under the
cabinet's centre, local +x out of the drawer fronts, +y the cabinet's left (seen from the front), z up. Parts:
- the carcass, 16 cm deep, 20 cm wide (``CAB_HALF``), 31.5 cm tall (``CAB_H``): visual side, top, back and plinth
  panels (hollow, so an open drawer shows its inside) over one collision box that fills the whole carcass;
- three drawers, ``drawer0`` (top), ``drawer1`` (middle), ``drawer2`` (bottom), each on a slide joint along local
  +x (joint ``drawer{i}``, range [0, ``TRAVEL`` = 11 cm], damping 5 N s/m, friction loss 0.5 N), centres at
  z = 26.5 / 19 / 11.5 cm (``HANDLE_Z``). A drawer is a visual front panel (1.5 cm thick, 19.4 x 7 cm, 5 mm
  proud of the carcass), a visual tray behind it (bottom, sides, back; 14 cm deep) and a handle: a horizontal
  bar (collision box, 10 cm long, 1.6 cm deep, 1.8 cm tall, ``BAR_HALF``, ``GRIP_CONTACT``) whose centre stands
  3 cm in front of the drawer front on two visual posts; the gripper's pads close on the bar's top and bottom.
Colliding pairs (12, all box-box or plane-box): the table vs the gripper (palm, 2 pads); the carcass box vs the
gripper; each drawer's bar vs the 2 pads. Excluded: each drawer vs the palm (``hand`` body; at a grasp the palm
stands 6 cm in front of the drawer fronts, behind the pads). The drawers are children of the cabinet body
(MuJoCo's parent filter drops drawer-carcass pairs) and fixtures do not collide with each other.
Physics choices (measured in CPU MuJoCo over random-keyframe episodes): the drawer fronts are visual only, since
the mocap weld can force a pad into the carcass box, and a colliding front then kicked its drawer out from behind
(a pad can therefore pass through the front of a pulled-out drawer); and the cabinet's damping is 10^4 rather
than 2000, at which a random pose pressed into the carcass shoved the cabinet by up to 45 cm and the drawers slid
out by their own inertia (up to 5 cm). Random poses still hook a bar now and then (no random-keyframe episode
succeeded: 0 of 100 in CPU MuJoCo, 0 of 64 in MJX).

Placement (the paper and RLBench's description leave it open here): the cabinet's fronts face +x, towards the
policy's front camera (at x = +0.77 m, looking at the table centre), yaw uniform in [-20, 20] deg about that
direction, centre uniform in x in [-8, 3] cm, y in [-7, 7] cm. Facing the front camera keeps the handles and the
pulled-out drawer in view of the only policy camera (a cabinet facing the robot base at -x would show that camera
its back panel); the floating gripper has no arm whose reach would favour the -x side. The range keeps the
footprint within |x|, |y| <= 0.2 m and every expert pose (the pulled-out handle plus a 6 cm retreat) inside
SCENE_BOUNDS. The carcass top (31.5 cm) stays below the gripper's home fingertips (34 cm), so the cabinet may
stand under the home pose. The bottom handle sits at 11.5 cm because the palm is 20 cm long along the opening
axis: with the fingers closing vertically its lower end is then 1.5 cm above the table.

Variations: 0 top, 1 middle, 2 bottom; instruction "open the {top|middle|bottom} drawer"; ``state.info['target']``
() int32 = the variation. All drawers start closed.
Success (RLBench's joint condition, with a closed-others rule added): the named drawer pulled out by at least
60 % of its travel (``OPEN_FRAC``) and the other two within 10 % of closed (``CLOSED_FRAC``). Nothing-grasped is
not part of it (as in RLBench's open_drawer and our turn_tap: the drawer's joint is the end state; a gripper
still holding the handle of an open drawer counts). ``in_target_region`` is the same joint test.
Expert (6 keyframes; the gripper's approach axis horizontal, pointing into the cabinet front along -n, n the
cabinet's +x axis in the world, the opening axis vertical so the pads close on the bar from above and below):
1. above the approach point: 9 cm in front of the handle at z = 0.42 m (turns from the top-down home while
   clear above the carcass);  2. descend to the handle's height (pre-grasp, 9 cm in front of the bar);
3. move in to the bar (the TCP on the bar's centre) and close;  4. pull straight out along n by ``PULL`` = 9.5 cm
(86 % of the travel, short of the joint limit so the pull never drags the cabinet);  5. release;  6. retreat 6 cm
further out along n.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import clip_to_bounds
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import mat_to_quat

DRAWERS = ("top", "middle", "bottom")
CAB_HALF = (0.08, 0.10)  # carcass half depth (local x) and half width (local y), m
CAB_H = 0.315  # carcass height (m)
PANEL = 0.01  # visual panel thickness (side, back)
HANDLE_Z = (0.265, 0.19, 0.115)  # drawer (front and handle) centre heights: top, middle, bottom (m)
FRONT_HALF = (0.0075, 0.097, 0.035)  # drawer front panel half extents (local x, y, z)
FRONT_X = CAB_HALF[0] - 0.0025  # drawer body origin (front panel centre): it stands 5 mm proud of the carcass
BAR_HALF = (0.008, 0.05, 0.009)  # handle bar half extents (depth, length, height)
BAR_X = FRONT_HALF[0] + 0.03  # bar centre in the drawer frame: 3 cm in front of the drawer's front face
TRAY_DEPTH = 0.14  # the visual tray behind the front (m)
TRAVEL = 0.11  # drawer slide range [0, TRAVEL] (m)
OPEN_FRAC = 0.6  # success: target drawer out by >= 60 % of TRAVEL ...
CLOSED_FRAC = 0.1  # ... and the other two within 10 % of TRAVEL of closed
PULL = 0.095  # expert pull distance (m)
APPROACH = 0.09  # pre-grasp: TCP this far in front of the bar centre (m)
HIGH_Z = 0.42  # TCP height of the first keyframe (m): the open gripper turns clear above the carcass
RETREAT = 0.06  # after the release the TCP backs off this far along the drawer axis (m)
YAW_RANGE = float(np.deg2rad(20.0))
CENTRE_LO, CENTRE_HI = (-0.08, -0.07), (0.03, 0.07)
CAB_DAMPING = 10000.0
DRAWER_DAMPING = 5.0  # N s/m on each slide
DRAWER_FRICTION = 0.5  # N (frictionloss) on each slide


class DrawerScene(TaskEnv):
    """A chest of three drawers with bar handles (see the module docstring)."""

    scene_name = "drawer"
    # Contacts at once (CPU MuJoCo, which makes up to 8 per box pair, MJX 4): the expert touches only the bar with
    # both pads (2 pairs, 8 contacts); random poses reached 3 pairs (11 contacts: pads, palm, carcass, table).
    max_contact_points = 16

    def add_scene(self, b: S.SceneBuilder) -> None:
        wood = (0.55, 0.38, 0.24, 1)
        front_rgba = (0.78, 0.62, 0.42, 1)
        inside = (0.42, 0.3, 0.2, 1)
        metal = (0.72, 0.74, 0.78, 1)
        cx, cy = CAB_HALF
        drawers = []
        for i, z in enumerate(HANDLE_Z):
            fx, fy, fz = FRONT_HALF
            tray_x = -fx - TRAY_DEPTH / 2
            tw = fy - 0.012  # tray half width (inside the carcass sides)
            post_half = ((BAR_X - BAR_HALF[0] - fx) / 2, 0.006, 0.006)
            post_x = fx + post_half[0]
            drawers.append(
                f"""<body name="drawer{i}" pos="{FRONT_X} 0 {z}">
                  <joint name="drawer{i}" type="slide" axis="1 0 0" range="0 {TRAVEL}" damping="{DRAWER_DAMPING:g}"
                         frictionloss="{DRAWER_FRICTION:g}" armature="0.01"/>
                  <inertial pos="{tray_x} 0 -0.01" mass="0.3" diaginertia="0.002 0.002 0.003"/>
                  {S.visual(f"drawer{i}_front", "box", FRONT_HALF, rgba=front_rgba)}
                  {S.geom(f"drawer{i}_bar", "box", BAR_HALF, pos=(BAR_X, 0, 0), rgba=metal, category=S.FIXTURE,
                          **GRIP_CONTACT)}
                  {S.visual(f"drawer{i}_post_l", "box", post_half, pos=(post_x, BAR_HALF[1] - 0.006, 0), rgba=metal)}
                  {S.visual(f"drawer{i}_post_r", "box", post_half, pos=(post_x, -BAR_HALF[1] + 0.006, 0), rgba=metal)}
                  {S.visual(f"drawer{i}_tray_bottom", "box", (TRAY_DEPTH / 2, tw, 0.004), pos=(tray_x, 0, -fz + 0.006),
                            rgba=inside)}
                  {S.visual(f"drawer{i}_tray_l", "box", (TRAY_DEPTH / 2, 0.004, 0.022), pos=(tray_x, tw, -fz + 0.028),
                            rgba=inside)}
                  {S.visual(f"drawer{i}_tray_r", "box", (TRAY_DEPTH / 2, 0.004, 0.022), pos=(tray_x, -tw, -fz + 0.028),
                            rgba=inside)}
                  {S.visual(f"drawer{i}_tray_back", "box", (0.004, tw, 0.022),
                            pos=(-fx - TRAY_DEPTH + 0.004, 0, -fz + 0.028), rgba=inside)}
                </body>"""
            )
        plinth_top = HANDLE_Z[-1] - FRONT_HALF[2] - 0.005
        b.add_body(
            f"""<body name="cabinet" pos="0 0 0">
            {planar_fixture_joints("cabinet", damping=CAB_DAMPING)}
            <inertial pos="0 0 {CAB_H / 2}" mass="5" diaginertia="0.05 0.05 0.03"/>
            {S.collision_twin("cabinet_col", "box", (cx, cy, CAB_H / 2), pos=(0, 0, CAB_H / 2), category=S.FIXTURE)}
            {S.visual("cabinet_side_l", "box", (cx, PANEL / 2, CAB_H / 2), pos=(0, cy - PANEL / 2, CAB_H / 2),
                      rgba=wood)}
            {S.visual("cabinet_side_r", "box", (cx, PANEL / 2, CAB_H / 2), pos=(0, -cy + PANEL / 2, CAB_H / 2),
                      rgba=wood)}
            {S.visual("cabinet_top", "box", (cx, cy, 0.0075), pos=(0, 0, CAB_H - 0.0075), rgba=wood)}
            {S.visual("cabinet_back", "box", (PANEL / 2, cy - PANEL, CAB_H / 2), pos=(-cx + PANEL / 2, 0, CAB_H / 2),
                      rgba=wood)}
            {S.visual("cabinet_plinth", "box", (cx - 0.005, cy - PANEL, plinth_top / 2),
                      pos=(0.005, 0, plinth_top / 2), rgba=wood)}
            {chr(10).join(drawers)}
            </body>"""
        )
        for i in range(len(HANDLE_Z)):
            b.exclude(f"drawer{i}", "hand")

    def __init__(self, config=None):
        super().__init__(config)
        self.drawer_qpos = np.array([self.joint_qpos(f"drawer{i}") for i in range(len(HANDLE_Z))])
        self.bar_geoms = np.array([self.geom_id(f"drawer{i}_bar") for i in range(len(HANDLE_Z))])
        self.cabinet_yaw_qpos = self.joint_qpos("cabinet_yaw")

    def sample_layout(self, key, variation):
        k_xy, k_yaw = jax.random.split(key)
        xy = jax.random.uniform(k_xy, (2,), minval=jnp.array(CENTRE_LO), maxval=jnp.array(CENTRE_HI))
        yaw = jax.random.uniform(k_yaw, (), minval=-YAW_RANGE, maxval=YAW_RANGE)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "cabinet_x", xy[0])
        qpos = self.set_joint(qpos, "cabinet_y", xy[1])
        qpos = self.set_joint(qpos, "cabinet_yaw", yaw)
        return qpos, {"target": jnp.asarray(variation, jnp.int32)}

    def drawer_openings(self, state: State) -> jax.Array:
        """(3,) slide positions (m, 0 = closed) of the top, middle and bottom drawers."""
        return state.data.qpos[self.drawer_qpos]


def handle_approach_orientation(n_xy: jax.Array) -> jax.Array:
    """(4,) wxyz gripper orientation for a horizontal approach along -n (n (2,) the unit drawer axis in the table
    plane) with the opening axis (TCP y) along world +z: TCP z = -n, TCP x = TCP y x TCP z."""
    z = jnp.array([-n_xy[0], -n_xy[1], 0.0])
    y = jnp.array([0.0, 0.0, 1.0])
    x = jnp.cross(y, z)
    return mat_to_quat(jnp.stack([x, y, z], axis=-1))


class OpenDrawer(DrawerScene):
    """``open_drawer``: "open the top / middle / bottom drawer" (see the module docstring)."""

    name = "open_drawer"
    num_variations = 3
    num_expert_keyframes = 6

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return f"open the {DRAWERS[variation]} drawer"

    def in_target_region(self, state: State) -> jax.Array:
        t = state.info["target"]
        q = self.drawer_openings(state)
        is_t = jnp.arange(q.shape[0]) == t
        opened = q[t] >= OPEN_FRAC * TRAVEL
        others_closed = jnp.all(jnp.where(is_t, True, q <= CLOSED_FRAC * TRAVEL))
        return opened & others_closed

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        t = state.info["target"] if variation is None else jnp.asarray(variation, jnp.int32)
        bar = state.data.geom_xpos[jnp.asarray(self.bar_geoms)[t]]  # (3,) bar centre
        yaw = state.data.qpos[self.cabinet_yaw_qpos]
        n_xy = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        n = jnp.concatenate([n_xy, jnp.zeros(1)])
        q = handle_approach_orientation(n_xy)
        pre = bar + APPROACH * n
        pulled = bar + PULL * n
        rows = [
            (pre.at[2].set(HIGH_Z), True, False),  # above the approach point, turned to face the cabinet
            (pre, True, False),  # pre-grasp: in front of the bar at its height
            (bar, False, True),  # pads around the bar, close
            (pulled, False, True),  # pull straight out along the drawer axis
            (pulled, True, True),  # release
            (pulled + RETREAT * n, True, False),  # back off
        ]
        K = len(rows)
        return KeyframeAction.create(
            pos=clip_to_bounds(jnp.stack([r[0] for r in rows])),
            quat=jnp.broadcast_to(q, (K, 4)),
            gripper_open=jnp.array([r[1] for r in rows]),
            ignore_collisions=jnp.array([r[2] for r in rows]),
        )
