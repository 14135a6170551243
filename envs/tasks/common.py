"""Helpers shared by the paper's tasks: colours, top-down gripper poses, region checks, spawn sampling, and
``TaskEnv``, the base class that adds the task interface (instructions, expert keyframes, per-scene colours)
to ``envs.world.TabletopEnv``.

Frames: world z up, metres, table top at z = 0 (envs/workspace.py). A *top-down* gripper pose has the TCP's
approach axis (+z) along world -z; its yaw ``psi`` is the angle of the TCP's x axis (the pads' width
direction) in the table plane, so the fingers open along the world direction ``psi + 90 deg``. A parallel
gripper is symmetric under a half turn, so every yaw is folded into (-pi/2, pi/2] before use.

Per-episode colours (jar colours are the variation): geom colours are a *model* field of MuJoCo, and a batch
of scenes shares one model. The colours of each scene therefore live in ``state.info`` and a task overrides
``TabletopEnv.geom_rgba(state) -> (ngeom, 4)``, the per-scene colour table that ``env.render`` passes to the
ray caster and that episodes store (tasks without per-episode colours keep the model's table).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs import workspace
from envs.world import KeyframeAction, State, TabletopEnv, mjx, quat_mul

# The 20 colours of RLBench's variation list (names as RLBench spells them; RGB in [0, 1]).
COLOURS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("red", (1.0, 0.0, 0.0)),
    ("maroon", (0.5, 0.0, 0.0)),
    ("lime", (0.0, 1.0, 0.0)),
    ("green", (0.0, 0.5, 0.0)),
    ("blue", (0.0, 0.0, 1.0)),
    ("navy", (0.0, 0.0, 0.5)),
    ("yellow", (1.0, 1.0, 0.0)),
    ("cyan", (0.0, 1.0, 1.0)),
    ("magenta", (1.0, 0.0, 1.0)),
    ("silver", (0.75, 0.75, 0.75)),
    ("gray", (0.5, 0.5, 0.5)),
    ("orange", (1.0, 0.5, 0.0)),
    ("olive", (0.5, 0.5, 0.0)),
    ("purple", (0.5, 0.0, 0.5)),
    ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)),
    ("violet", (0.5, 0.0, 1.0)),
    ("rose", (1.0, 0.0, 0.5)),
    ("black", (0.0, 0.0, 0.0)),
    ("white", (1.0, 1.0, 1.0)),
)
COLOUR_NAMES: tuple[str, ...] = tuple(n for n, _ in COLOURS)
COLOUR_RGB = np.asarray([c for _, c in COLOURS], np.float32)  # (20, 3)

SPAWN_HALF = 0.2  # every object spawns with |x|, |y| <= 0.2 m (lift and transport poses stay inside SCENE_BOUNDS)
# Keyframe positions are clipped to SCENE_BOUNDS shrunk by this margin (m).
BOUNDS_MARGIN = 0.01

# Gripper footprint (half extents in the TCP frame's x, y) for clearance checks: the palm, and the open pads.
PALM_FOOT = (S.PALM_HALF[0], S.PALM_HALF[1])
PADS_FOOT = (S.PAD_HALF[0], S.FINGER_TRAVEL + 2 * S.PAD_HALF[1])
# World height of the palm's underside above the TCP of a top-down gripper (m).
PALM_ABOVE_TCP = -(S.PALM_Z + S.PALM_HALF[2])  # 0.03
FINGERTIP_BELOW_TCP = S.PAD_Z + S.PAD_HALF[2]  # 0.01

# Contact parameters of every graspable part's collision geom (``S.geom(..., **GRIP_CONTACT)``); priority=1 makes
# them (not a mix with the pad's) govern the part's contacts. solref 0.01 (the stiffest MuJoCo allows at
# sim_dt 5 ms; default 0.02): the fingers close at ~0.5 m/s and a soft contact lets a pad sink ~v * timeconst
# into a part before stopping, which on a thin part (the phone) is enough for the pad to ride over its top
# edge. Torsional friction (condim 4) and the pads' sliding friction 1.5. See also ``TaskEnv.impratio``.
GRIP_CONTACT = dict(friction=(1.5, 0.03, 0.0001), condim=4, priority=1, solref=(0.01, 1.0))


# ----------------------------------------------------------------------------------------------- rotations
def yaw_quat(yaw: jax.Array) -> jax.Array:
    """(4,) wxyz rotation by ``yaw`` (rad) about world z."""
    yaw = jnp.asarray(yaw, jnp.float32)
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def quat_yaw(q: jax.Array) -> jax.Array:
    """Yaw (rad) of a wxyz quaternion's x axis projected on the table plane (exact for z rotations)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def fold_yaw(yaw: jax.Array) -> jax.Array:
    """Fold a gripper yaw into (-pi/2, pi/2] (a parallel gripper is symmetric under a half turn)."""
    return jnp.pi / 2 - jnp.mod(jnp.pi / 2 - yaw, jnp.pi)


def top_down_quat(yaw: jax.Array) -> jax.Array:
    """(4,) wxyz, w >= 0: gripper pointing down, TCP x axis at ``yaw`` in the table plane."""
    q = quat_mul(yaw_quat(yaw), jnp.asarray(S.DOWN_QUAT, jnp.float32))
    return jnp.where(q[0] < 0, -q, q)


def rot2(yaw: jax.Array) -> jax.Array:
    """(2, 2) rotation matrix of ``yaw`` (rad)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def to_local(p_xy: jax.Array, origin_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """World table-plane point(s) (..., 2) into the frame at ``origin_xy`` rotated by ``yaw``."""
    return (p_xy - origin_xy) @ rot2(yaw)


def to_world(p_local: jax.Array, origin_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """Inverse of ``to_local``: (..., 2) local -> world."""
    return p_local @ rot2(yaw).T + origin_xy


def tilt_cos(xmat: jax.Array) -> jax.Array:
    """Cosine of the angle between a body's z axis and world z (xmat (3, 3) or (9,) row-major)."""
    return jnp.reshape(xmat, (3, 3))[2, 2]


# ----------------------------------------------------------------------------------------------- regions
def in_box(
    p: jax.Array, centre: jax.Array, yaw: jax.Array, half: Sequence[float], z_range: Sequence[float]
) -> jax.Array:
    """Point p (3,) inside the vertical box centred (xy) at ``centre`` (2,), yawed by ``yaw``, with table-plane
    half extents ``half`` (2,) and absolute heights z in [z_range[0], z_range[1]] (m)."""
    loc = to_local(p[:2], centre, yaw)
    h = jnp.asarray(half, jnp.float32)
    return jnp.all(jnp.abs(loc) <= h) & (p[2] >= z_range[0]) & (p[2] <= z_range[1])


def in_cylinder(p: jax.Array, centre: jax.Array, radius: float, z_range: Sequence[float]) -> jax.Array:
    """Point p (3,) within ``radius`` (m) of the vertical axis through ``centre`` (2,), z within ``z_range``."""
    return (jnp.linalg.norm(p[:2] - centre) <= radius) & (p[2] >= z_range[0]) & (p[2] <= z_range[1])


def clip_to_bounds(p: jax.Array, margin: float = BOUNDS_MARGIN) -> jax.Array:
    """Clip positions (..., 3) into SCENE_BOUNDS shrunk by ``margin``."""
    b = workspace.bounds_array()
    return jnp.clip(p, jnp.asarray(b[0] + margin), jnp.asarray(b[1] - margin))


# ----------------------------------------------------------------------------------------------- sampling
def sample_separated(
    key: jax.Array,
    n: int,
    lo: Sequence[float],
    hi: Sequence[float],
    min_dist: float | np.ndarray,
    tries: int = 64,
    fixed: jax.Array | None = None,
    fixed_dist: float | np.ndarray = 0.0,
) -> jax.Array:
    """(n, 2) points drawn uniformly in the rectangle [lo, hi] (m) with pairwise distance >= ``min_dist``.

    Sequential rejection with a static number of ``tries`` per point: point i takes the first of its candidates
    that clears all earlier points (and the ``fixed`` (F, 2) points by ``fixed_dist``), or, when none does, the
    candidate farthest from them (so the result is always defined; with the bounds used here the fallback is
    practically never taken). ``min_dist`` may be an (n, n) matrix, ``fixed_dist`` an (n, F) matrix.
    """
    md = np.broadcast_to(np.asarray(min_dist, np.float32), (n, n))
    lo_a, hi_a = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    cand = jax.random.uniform(key, (n, tries, 2), minval=lo_a, maxval=hi_a)
    pts: list[jax.Array] = []
    for i in range(n):  # n is a small static number of objects
        c = cand[i]  # (T, 2)
        slack = jnp.full((tries,), jnp.inf)
        for j, p in enumerate(pts):
            slack = jnp.minimum(slack, jnp.linalg.norm(c - p, axis=-1) - md[i, j])
        if fixed is not None:
            fd = np.broadcast_to(np.asarray(fixed_dist, np.float32), (n, fixed.shape[0]))
            d = jnp.linalg.norm(c[:, None] - fixed[None], axis=-1) - jnp.asarray(fd[i])[None]
            slack = jnp.minimum(slack, d.min(-1))
        ok = slack >= 0
        idx = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(slack))
        pts.append(c[idx])
    return jnp.stack(pts)


def footprint_clearance(
    xy: jax.Array, yaw: jax.Array, half: Sequence[float], obs_xy: jax.Array, obs_r: jax.Array, active: jax.Array
) -> jax.Array:
    """Smallest gap (m) between a gripper footprint rectangle (TCP at ``xy`` (2,), yaw ``yaw``, half extents
    ``half`` along the TCP x, y axes) and obstacle discs ``obs_xy`` (M, 2), radii ``obs_r`` (M,); obstacles with
    ``active`` False are ignored (+inf). Negative: overlap."""
    loc = to_local(obs_xy, xy, yaw)  # (M, 2)
    d = jnp.linalg.norm(jnp.maximum(jnp.abs(loc) - jnp.asarray(half, jnp.float32), 0.0), axis=-1) - obs_r
    return jnp.min(jnp.where(active, d, jnp.inf))


def yaw_candidates(n: int = 12) -> jax.Array:
    """(n,) yaws evenly spread over (-pi/2, pi/2]."""
    return -jnp.pi / 2 + (jnp.arange(n) + 1) * (jnp.pi / n)


SQUARE_OFFSETS_DEG = (0.0, -15.0, 15.0)
# A grasp 15 deg off a square's flats must be one 5 mm clearance bin better than an aligned one to be chosen
# (pads closing on an edge push the object round; aligned grasps are the clean case).
SQUARE_OFFSET_PENALTY = np.abs(np.asarray(SQUARE_OFFSETS_DEG * 2, np.float32)) / 15.0 * 1.01


def square_grasp_yaws(obj_yaw: jax.Array, offsets_deg: Sequence[float] = SQUARE_OFFSETS_DEG) -> jax.Array:
    """Gripper yaws that close across the flats of a square object yawed ``obj_yaw`` (within the offsets),
    folded into (-pi/2, pi/2]: (2 * len(offsets),), aligned with SQUARE_OFFSET_PENALTY."""
    off = jnp.deg2rad(jnp.asarray(offsets_deg, jnp.float32))
    return fold_yaw(jnp.concatenate([obj_yaw + off, obj_yaw + jnp.pi / 2 + off]))


def best_yaw(
    xy: jax.Array,
    tcp_z: jax.Array,
    obs_xy: jax.Array,
    obs_r: jax.Array,
    obs_top: jax.Array,
    yaws: jax.Array | None = None,
    prefer: jax.Array | None = None,
    penalty: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Top-down gripper yaw among ``yaws`` (default: 12 over (-pi/2, pi/2]) that keeps the open gripper clearest
    of the obstacle discs ``obs_xy`` (M, 2), radii ``obs_r`` (M,) when its TCP is at (xy, tcp_z): the pads'
    footprint against every obstacle, the palm's against obstacles whose top ``obs_top`` (M,) rises above the
    palm's underside. Clearances above 4 cm count as equal; candidates are ranked by clearance in 5 mm bins
    minus ``penalty`` (bins, per candidate), ties go to the yaw closest to ``prefer`` (default 0, the home
    yaw). Returns (yaw, clearance in m)."""
    yaws = yaw_candidates() if yaws is None else yaws
    palm_bottom = tcp_z + PALM_ABOVE_TCP
    tall = obs_top > palm_bottom - 0.005

    def score(y):
        pads = footprint_clearance(xy, y, PADS_FOOT, obs_xy, obs_r, jnp.ones_like(tall))
        palm = footprint_clearance(xy, y, PALM_FOOT, obs_xy, obs_r, tall)
        return jnp.minimum(pads, palm)

    sc = jax.vmap(score)(yaws)
    pref = jnp.zeros(()) if prefer is None else prefer
    dyaw = jnp.abs(fold_yaw(yaws - pref))
    pen = jnp.zeros_like(yaws) if penalty is None else penalty
    key = jnp.floor(jnp.minimum(sc, 0.04) / 0.005) - pen - 1e-3 * dyaw
    i = jnp.argmax(key)
    return yaws[i], sc[i]


# ----------------------------------------------------------------------------------------------- keyframes
def keyframes(rows: Sequence[tuple]) -> KeyframeAction:
    """Stack keyframe rows ``(pos (3,), yaw (), gripper_open bool, ignore_collisions bool)`` (top-down poses)
    into a (K,)-stacked KeyframeAction; positions are clipped into SCENE_BOUNDS."""
    pos = clip_to_bounds(jnp.stack([jnp.asarray(r[0], jnp.float32) for r in rows]))
    quat = jnp.stack([top_down_quat(r[1]) for r in rows])
    return KeyframeAction.create(
        pos=pos,
        quat=quat,
        gripper_open=jnp.array([bool(r[2]) for r in rows]),
        ignore_collisions=jnp.array([bool(r[3]) for r in rows]),
    )


def random_keyframes(key: jax.Array, n: int, k: int | None = None) -> KeyframeAction:
    """(k,) random keyframes (the negative-test baseline): ``n`` poses uniform in SCENE_BOUNDS shrunk by 2 cm (z
    >= 1 cm above the table), random yaw and a tilt of up to 0.5 rad about the TCP x axis, random gripper state;
    slots beyond ``n`` (when k > n) repeat the last pose."""
    k = n if k is None else k
    b = workspace.bounds_array()
    kp, ky, kt, kg = jax.random.split(key, 4)
    lo = jnp.asarray(b[0] + np.array([0.02, 0.02, 0.05], np.float32))
    pos = jax.random.uniform(kp, (n, 3), minval=lo, maxval=jnp.asarray(b[1] - 0.02))
    yaw = jax.random.uniform(ky, (n,), minval=-jnp.pi, maxval=jnp.pi)
    tilt = jax.random.uniform(kt, (n,), minval=-0.5, maxval=0.5)
    tq = jnp.stack([jnp.cos(tilt / 2), jnp.sin(tilt / 2), 0 * tilt, 0 * tilt], -1)
    quat = jax.vmap(quat_mul)(jax.vmap(top_down_quat)(yaw), tq)
    grip = jax.random.bernoulli(kg, 0.5, (n,))
    idx = jnp.minimum(jnp.arange(k), n - 1)
    return KeyframeAction.create(pos[idx], quat[idx], grip[idx], jnp.zeros(k, bool))


def prism_mesh(builder: S.SceneBuilder, name: str, radius: float, half_height: float, sides: int) -> None:
    """Register a regular ``sides``-gon prism mesh (the collision stand-in for a cylinder) on ``builder``."""
    if 2 * sides > 24:
        raise ValueError(f"prism {name!r}: {2 * sides} vertices; keep convex meshes <= 24 vertices")
    builder.add_mesh(name, S.prism_vertices(radius, half_height, sides))


# ----------------------------------------------------------------------------------------------- base class
class TaskEnv(TabletopEnv):
    """A task of the paper's suite: a TabletopEnv plus instructions, expert keyframes and success.

    Subclasses set ``name``, ``num_variations``, ``num_expert_keyframes`` and implement ``instruction``,
    ``success``, ``expert_keyframes`` (and the scene's ``build_scene`` / ``sample_layout``).
    """

    num_expert_keyframes: int = 0
    scene_name: str = ""
    # MuJoCo's friction-to-normal impedance ratio (option/impratio; MuJoCo's default is 1). Soft friction lets a
    # grasped object creep down between the pads under its weight (measured in MJX at impratio 1: lids turned
    # edge-on within one transport, 1 in 3 close_jar episodes failed); impratio 3 stiffens friction 3x and stops
    # it. impratio 10 made MJX blow up (NaN) when a pad closed on a lid's edge. SceneBuilder has no field for it
    # (yet), so it is set on the compiled model here.
    impratio: float = 3.0
    # MJX-JAX contact budget (MJCF custom numerics, mjx.md 1.6): ``max_geom_pairs`` runs each collision function
    # only on the k pairs of its group (same geom types and condim) whose bounding spheres are nearest, and
    # ``max_contact_points`` passes only the k deepest contacts of each condim group to the solver. Without them
    # every candidate pair is collided and every box pair adds 4 contacts to the solver at every step; with them
    # (and two excluded pairs) the jars scene ran 4x faster on CPU (measured against pick_block in one process).
    # Scenes set limits above the most contacts they hold at once: counted in CPU MuJoCo over expert episodes
    # (which makes up to 8 contacts per box pair, MJX 4): at most 4 touching pairs in every scene, and 24 / 16 /
    # 8 / 12 contacts in the jars / grill / tap / phone scenes. ``max_geom_pairs`` ranks pairs by bounding-sphere
    # distance, so it is only safe among small geoms: a big fixture (grill, tap base) overlaps the spheres of
    # everything near it and crowds the touching pair out (measured: meat_off_grill fell to 8/16 at k = 6); only
    # the jars scene uses it.
    max_contact_points: int | None = 16
    max_geom_pairs: int | None = None

    def build_scene(self, b: S.SceneBuilder) -> None:
        """The scene (``add_scene``) plus the contact budget (the custom numerics above)."""
        self.add_scene(b)
        nums = {"max_contact_points": self.max_contact_points, "max_geom_pairs": self.max_geom_pairs}
        nums = {k: int(v) for k, v in nums.items() if v is not None}
        if nums:
            # SceneBuilder has no <custom> section (yet): append one to this builder's document.
            base_xml = b.xml
            custom = "".join(f'<numeric name="{k}" data="{v}"/>' for k, v in nums.items())

            def xml() -> str:
                return base_xml().replace("</mujoco>", f"  <custom>{custom}</custom>\n</mujoco>")

            b.xml = xml

    def add_scene(self, b: S.SceneBuilder) -> None:
        """Add the task's bodies, meshes and contact excludes to the builder."""
        raise NotImplementedError

    def __init__(self, config=None):
        super().__init__(config)
        if self.impratio != self.mj_model.opt.impratio:
            self.mj_model.opt.impratio = self.impratio
            self.mjx_model = mjx.put_model(self.mj_model, impl="jax")

    def scene_xml(self) -> str:
        """The MJCF text of this task's scene (tasks of one scene return the identical string)."""
        b = S.SceneBuilder(timestep=self.config.sim_dt)
        self.build_scene(b)
        return b.xml()

    # --------------------------------------------------------------- language
    @classmethod
    def instruction_for(cls, variation: int) -> str:
        """The instruction of a (valid) variation; subclasses implement it (no env needs to be built)."""
        raise NotImplementedError

    @classmethod
    def instructions_of(cls) -> list[str]:
        """The instruction of every variation, in variation order."""
        return [cls.instruction_for(v) for v in range(cls.num_variations)]

    def instruction(self, variation: int) -> str:
        """The language instruction of ``variation`` (ValueError when out of range)."""
        try:
            v = int(variation)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}: variation must be an int, got {variation!r}") from None
        if not 0 <= v < self.num_variations:
            raise ValueError(f"{self.name}: variation {variation!r} out of range [0, {self.num_variations})")
        return type(self).instruction_for(v)

    # --------------------------------------------------------------- helpers
    def set_free(self, qpos: jax.Array, body: str, pos: jax.Array, yaw: jax.Array) -> jax.Array:
        """Write a free body's position (3,) and yaw (rad, about z) into qpos (nq,)."""
        a = self.body_qpos(body)
        return qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(yaw_quat(yaw))

    def set_joint(self, qpos: jax.Array, joint: str, value: jax.Array) -> jax.Array:
        a = self.joint_qpos(joint)
        return qpos.at[a].set(value)

    def body_pos(self, state: State, body: str) -> jax.Array:
        return state.data.xpos[self.body_id(body)]

    def body_yaw(self, state: State, body: str) -> jax.Array:
        return quat_yaw(state.data.xquat[self.body_id(body)])

    def body_xmat(self, state: State, body: str) -> jax.Array:
        return state.data.xmat[self.body_id(body)]

    def in_target_region(self, state: State) -> jax.Array:
        """The region (or joint) part of ``success`` without the nothing-grasped condition."""
        raise NotImplementedError

    def expert_keyframes(self, state: State, variation: jax.Array | None = None) -> KeyframeAction:
        """(K,)-stacked keyframes of the scripted expert for ``variation`` (default: the state's)."""
        raise NotImplementedError


def planar_fixture_joints(prefix: str, damping: float = 400.0, armature: float = 0.05) -> str:
    """MJCF joints (slide x, slide y, hinge z) of a fixture that is placed per episode through qpos.

    Fixtures ride on these heavily damped planar joints instead of a free joint: their pose lives in qpos (so a
    stored qpos re-renders the scene), gravity has no degree of freedom to act on and they need no table
    contact; a push of 20 N moves one by ~5 cm/s. Joints: ``{prefix}_x``, ``{prefix}_y``, ``{prefix}_yaw``.
    """
    a = f'damping="{damping:g}" armature="{armature:g}"'
    return (
        f'<joint name="{prefix}_x" type="slide" axis="1 0 0" {a}/>'
        f'<joint name="{prefix}_y" type="slide" axis="0 1 0" {a}/>'
        f'<joint name="{prefix}_yaw" type="hinge" axis="0 0 1" {a}/>'
    )


def deg(x: float) -> float:
    return x * math.pi / 180.0



def _pick_block_task():
    """Build the PickBlockTask class lazily (envs.tasks.pick_block imports nothing from here)."""
    from envs.tasks.pick_block import BLOCK_HALF, PickBlock

    class PickBlockTask(TaskEnv, PickBlock):
        """``pick_block`` (the world's smoke task, not a paper task) with the task interface: one variation,
        "pick up the block", the 3-keyframe pick-and-lift expert of ``envs.tasks.pick_block``. Its physics is the
        world's as the lead built it (MuJoCo's default impratio, no contact budget): the timing baseline."""

        name = "pick_block"
        num_variations = 1
        num_expert_keyframes = 3
        impratio = 1.0
        max_contact_points = None
        max_geom_pairs = None

        def add_scene(self, b: S.SceneBuilder) -> None:
            PickBlock.build_scene(self, b)

        @classmethod
        def instruction_for(cls, variation: int) -> str:
            return "pick up the block"

        def in_target_region(self, state: State) -> jax.Array:
            return self.block_pose(state)[0][2] > BLOCK_HALF + 0.05

        def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
            return self.pick_keyframes(state)

    return PickBlockTask


def __getattr__(attr):
    if attr == "PickBlockTask":
        cls = _pick_block_task()
        globals()["PickBlockTask"] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")
