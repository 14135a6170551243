"""The blocks scene and its task ``stack_blocks`` (RLBench namesake, re-implemented).

Scene:
- a platform: a fixture on damped planar joints (``envs.tasks.mjcf.planar_fixture_joints``), a 10 x 10 x 1.5 cm
  box (``PLAT_HALF``) whose top (z = ``PLAT_TOP`` = 1.5 cm) is where the stack goes;
- eight 4.5 cm cubes (``BLOCK``), bodies ``block0`` .. ``block7``. Slots 0-3 wear the variation's colour (the
  *target* blocks), slots 4-7 a distractor colour each (drawn per episode: four distinct colours among the 19
  others). Target blocks are free bodies (60 g) with a visible collision box (``**GRIP_CONTACT``).
  Distractor blocks are *visual-only* cubes on damped planar joints (pose in qpos, never moved).

Colliding pairs (24, the MJX budget; ``len(scene.colliding_pairs(env.mj_model))``): each target block vs the
table (4), the platform (4), the two pads (8) and every other target block (6); the pads vs the table (2). All
box-box or plane-box. Left out (cost): every target block vs the palm (the pads reach 4 cm past the palm, and a
4.5 cm cube grasped at its centre keeps its top 0.75 cm below the palm's underside, so the expert never needs
it); the palm vs the table (the pads meet the table first in any top-down pose); the gripper vs the platform
(a block's centre is grasped 2.75 cm above its bottom, so the fingertips stay clear of the platform).
Why distractors do not collide: eight fully colliding cubes would need 8 (table) + 8 (platform) + 28 (cube
pairs) + 16 (pads) = 60 pairs, and even the 4 distractors vs the table alone (4 more) exceed the 24-pair
budget. So the distractors are obstacles to see, not to touch: a gripper passes through them, and closing on
one grasps nothing. The slot of a block (target or distractor) is fixed by its index; its position, yaw and
colour are drawn per episode, so the index tells a policy nothing it cannot see.

Variations (60): variation ``v`` -> colour ``COLOUR_NAMES[v % 20]`` (``envs.tasks.layout.COLOURS`` order), count
``N = 2 + v // 20`` (0-19 stack 2, 20-39 stack 3, 40-59 stack 4); instruction "stack {N} {colour} blocks".
``state.info``: ``colour_idx`` (8,) colour index of every block slot, ``rgb`` (8, 3) their colours (through
``geom_rgba(state)``), ``target`` () the target colour index, ``count`` () N.
Layout: the platform's centre uniform in [-0.1, 0.1]^2 with a random yaw; the eight blocks' centres in
[-0.175, 0.175]^2 (so every block stays within ``SPAWN_HALF``), at least 9 cm apart and 12 cm from the
platform's centre (the open pads, 5.2 cm from the TCP across the opening, clear a cube's corner at 9 cm at
some square grasp yaw, and at any yaw over the platform), random yaws.

Success (``in_target_region``): a tower of exactly N target blocks on the platform, and nothing grasped:
- level 0: a target block whose centre lies over the platform's top (platform frame |x|, |y| <= 5 cm) at height
  PLAT_TOP + BLOCK / 2 within +-1 cm (``STACK_DZ``);
- level k: a target block within 2.25 cm (half a block, ``STACK_XY``) horizontally of a level k-1 block and one
  block height (4.5 cm +- 1 cm) above it;
- the tower's height (the highest non-empty level, + 1) equals N, and exactly N target blocks have their
  centres over the platform's footprint (above its top). Extra target blocks are *not* allowed, on the tower
  or beside it on the platform: otherwise stacking all four would solve every count and the count in the
  instruction would not matter. Distractors cannot be on the stack (they do not collide and never move).
Expert (24 keyframes, ``num_expert_keyframes`` = 4 x 6, static for all 60 variations): four pick-and-place
slots (``envs.tasks.expert.pick_and_place``). Slot i < N picks the i-th nearest target block to the platform:
above it (yaw across its flats that keeps the open pads clearest of the other blocks and the platform), grasp
0.5 cm above its centre, lift to 0.25 m (a held cube's bottom then clears a 3-block stack by 7 cm), over the
platform's centre, turn to the platform's yaw (mod 90 deg, the smaller turn) while lowering, release with the
block's bottom 0.5 cm above PLAT_TOP + i * BLOCK, retreat straight up to 0.25 m. A slot i >= N is six hover
moves with the gripper open, alternating 5 cm up and down above the stack (every keyframe a real move, nothing
touched), so K is the same for every count. An expert called with another variation stacks that variation's
count; with another colour it picks the distractor slots (nothing is lifted).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.tasks.expert import keyframes, pick_and_place
from envs.tasks.grasp import SQUARE_OFFSET_PENALTY, best_yaw, square_grasp_yaws
from envs.tasks.layout import COLOUR_NAMES, COLOUR_RGB, sample_separated, to_local
from envs.tasks.mjcf import GRIP_CONTACT, planar_fixture_joints
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import quat_yaw

N_COLOURS = len(COLOUR_NAMES)  # 20
COUNTS = (2, 3, 4)
N_BLOCKS = 8
N_TARGET = 4  # slots 0..3 wear the target colour, 4..7 the distractors
BLOCK = 0.045  # cube edge (m)
HALF = BLOCK / 2
BLOCK_MASS = 0.06
PLAT_HALF = (0.05, 0.05, 0.0075)
PLAT_TOP = 2 * PLAT_HALF[2]
CORNER = HALF * 2**0.5  # obstacle radius of a cube (m)
PLAT_CORNER = PLAT_HALF[0] * 2**0.5
LIFT_Z = 0.25
GRASP_DZ = 0.005  # TCP above the block's centre when grasping
DROP_DZ = 0.005  # blocks are released with their bottom this far above their support
HOVER_DZ = 0.05  # trailing hover moves (unused pick-and-place slots) go this far above LIFT_Z and back
PLAT_RANGE = 0.10  # platform centre in [-0.1, 0.1]^2
BLOCK_RANGE = 0.175  # block centres in [-0.175, 0.175]^2
BLOCK_SEP = 0.09
PLAT_SEP = 0.12

# Success (see the module docstring)
STACK_XY = 0.5 * BLOCK
STACK_DZ = 0.01


def fold_quarter(a: jax.Array) -> jax.Array:
    """Fold an angle into (-pi/4, pi/4] (a cube's yaw is defined modulo a quarter turn)."""
    return jnp.pi / 4 - jnp.mod(jnp.pi / 4 - a, jnp.pi / 2)


def _warn_xla_cpu_eigen() -> None:
    """This scene's batched MJX physics deadlocks on XLA:CPU (compiles, then every thread idles) at 8-16 scenes;
    1-2 scenes run. Single-threaded Eigen (XLA_FLAGS=--xla_cpu_multi_thread_eigen=false) let a 16-scene physics
    benchmark finish but not a batch-12 expert run (measured 2026-12-22, benchmarks/BENCHMARKS.md, CPU "MJX
    physics"). Say so up front instead of letting a run hang silently."""
    import warnings

    if jax.default_backend() == "cpu":
        warnings.warn("the blocks scene's batched MJX physics hangs on XLA:CPU at >= 8 scenes: on a CPU use batches "
                      "of <= 2 scenes or envs.cpu_reference (CPU MuJoCo); GPUs are not affected as far as known",
                      RuntimeWarning, stacklevel=3)


class BlocksScene(TaskEnv):
    """A platform and eight coloured cubes (see the module docstring)."""

    scene_name = "blocks"
    num_variations = len(COUNTS) * N_COLOURS
    # Counted in CPU MuJoCo over count-4 expert episodes: at most 6 touching pairs at once (a 4-block stack: the
    # platform and 3 cube pairs, with both pads on its top cube) and 32 contacts (CPU makes up to 8 per box pair,
    # MJX 4: at most 24 in MJX). 40 leaves headroom for a policy that pushes cubes together (see TaskEnv).
    max_contact_points = 40
    max_geom_pairs = None

    # --------------------------------------------------------------- scene
    def add_scene(self, b: S.SceneBuilder) -> None:
        px, py, pz = PLAT_HALF
        b.add_body(
            f"""<body name="platform" pos="0 0 {pz}">
            {planar_fixture_joints("platform")}
            <inertial pos="0 0 0" mass="0.5" diaginertia="0.0005 0.0005 0.0008"/>
            {S.geom("platform", "box", PLAT_HALF, rgba=(0.35, 0.36, 0.4, 1), category=S.FIXTURE)}
            {S.visual("platform_top", "box", (px - 0.006, py - 0.006, 0.0005), pos=(0, 0, pz),
                      rgba=(0.55, 0.56, 0.6, 1))}
            </body>"""
        )
        inertia = f"{BLOCK_MASS * BLOCK**2 / 6:.3g}"
        for i in range(N_BLOCKS):
            x, y = -0.15 + 0.1 * (i % 4), 0.25 + 0.06 * (i // 4)  # model pose only; reset places them
            if i < N_TARGET:
                b.add_body(
                    f"""<body name="block{i}" pos="{x:g} {y:g} {HALF}"><freejoint name="block{i}_free"/>
                    <inertial pos="0 0 0" mass="{BLOCK_MASS}" diaginertia="{inertia} {inertia} {inertia}"/>
                    {S.geom(f"block{i}", "box", (HALF,) * 3, rgba=(0.8, 0.1, 0.1, 1), category=S.OBJECT,
                            collide_with=S.TABLE | S.OBJECT | S.GRIPPER | S.FIXTURE, **GRIP_CONTACT)}
                    </body>"""
                )
                b.exclude(f"block{i}", "hand")  # the palm (see the module docstring)
            else:
                b.add_body(
                    f"""<body name="block{i}" pos="{x:g} {y:g} {HALF}">
                    {planar_fixture_joints(f"block{i}")}
                    <inertial pos="0 0 0" mass="{BLOCK_MASS}" diaginertia="{inertia} {inertia} {inertia}"/>
                    {S.visual(f"block{i}", "box", (HALF,) * 3, rgba=(0.1, 0.1, 0.8, 1))}
                    </body>"""
                )
        for body in ("hand", "finger_left_body", "finger_right_body"):
            b.exclude("platform", body)
        b.exclude("world", "hand")  # palm vs table

    def __init__(self, config=None):
        super().__init__(config)
        _warn_xla_cpu_eigen()
        self.block_geoms = np.array([self.geom_id(f"block{i}") for i in range(N_BLOCKS)])
        self.block_bodies = np.array([self.body_id(f"block{i}") for i in range(N_BLOCKS)])
        self.target_geoms = self.block_geoms[:N_TARGET]
        self.platform_body = self.body_id("platform")

    # --------------------------------------------------------------- language
    @staticmethod
    def colour_of(variation) -> int:
        return int(variation) % N_COLOURS

    @staticmethod
    def count_of(variation) -> int:
        return COUNTS[int(variation) // N_COLOURS]

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return f"stack {cls.count_of(variation)} {COLOUR_NAMES[cls.colour_of(variation)]} blocks"

    # --------------------------------------------------------------- layout
    def sample_layout(self, key, variation):
        k_p, k_py, k_xy, k_yaw, k_col = jax.random.split(key, 5)
        variation = jnp.asarray(variation, jnp.int32)
        colour = variation % N_COLOURS
        count = 2 + variation // N_COLOURS
        # four distinct distractor colours among the 19 others
        others = jax.random.permutation(k_col, N_COLOURS - 1)[: N_BLOCKS - N_TARGET]
        others = jnp.where(others >= colour, others + 1, others)
        colour_idx = jnp.concatenate([jnp.full((N_TARGET,), colour), others]).astype(jnp.int32)
        rgb = jnp.asarray(COLOUR_RGB)[colour_idx]
        p_xy = jax.random.uniform(k_p, (2,), minval=-PLAT_RANGE, maxval=PLAT_RANGE)
        p_yaw = jax.random.uniform(k_py, (), minval=-jnp.pi, maxval=jnp.pi)
        xy = sample_blocks(k_xy, p_xy)
        yaws = jax.random.uniform(k_yaw, (N_BLOCKS,), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = self.set_joint(qpos, "platform_x", p_xy[0])
        qpos = self.set_joint(qpos, "platform_y", p_xy[1])
        qpos = self.set_joint(qpos, "platform_yaw", p_yaw)
        m = self.mj_model
        for i in range(N_BLOCKS):
            if i < N_TARGET:
                qpos = self.set_free(qpos, f"block{i}", jnp.array([xy[i, 0], xy[i, 1], HALF]), yaws[i])
            else:  # planar joints: offsets from the body's model position
                x0, y0 = m.body_pos[self.body_id(f"block{i}")][:2]
                qpos = self.set_joint(qpos, f"block{i}_x", xy[i, 0] - x0)
                qpos = self.set_joint(qpos, f"block{i}_y", xy[i, 1] - y0)
                qpos = self.set_joint(qpos, f"block{i}_yaw", yaws[i])
        info = {"colour_idx": colour_idx, "rgb": rgb, "target": colour.astype(jnp.int32),
                "count": count.astype(jnp.int32)}
        return qpos, info

    def geom_rgba(self, state: State) -> jax.Array:
        """(ngeom, 4): the model's colours with every block in its episode colour (``state.info['rgb']``)."""
        return super().geom_rgba(state).at[self.block_geoms, :3].set(state.info["rgb"])

    # --------------------------------------------------------------- state helpers
    def block_pos(self, state: State) -> jax.Array:
        """(8, 3) block centres (m)."""
        return state.data.xpos[self.block_bodies]

    def platform_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Platform centre (2,) and yaw ()."""
        return state.data.xpos[self.platform_body, :2], quat_yaw(state.data.xquat[self.platform_body])

    def tower_height(self, state: State) -> tuple[jax.Array, jax.Array]:
        """(height of the tallest tower of target blocks on the platform, number of target blocks over the
        platform's footprint); see the module docstring."""
        p = self.block_pos(state)[:N_TARGET]  # (4, 3)
        c, yaw = self.platform_pose(state)
        loc = to_local(p[:, :2], c, yaw)
        over = jnp.all(jnp.abs(loc) <= PLAT_HALF[0], -1)
        on_plat = over & (p[:, 2] >= PLAT_TOP)
        level = on_plat & (jnp.abs(p[:, 2] - (PLAT_TOP + HALF)) <= STACK_DZ)  # (4,) level 0
        dxy = jnp.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)  # [j, i]
        dz = p[:, None, 2] - p[None, :, 2]
        above = (dxy <= STACK_XY) & (jnp.abs(dz - BLOCK) <= STACK_DZ)  # block j one level above block i
        height = jnp.any(level).astype(jnp.int32)
        for _ in range(N_TARGET - 1):
            level = jnp.any(above & level[None, :], -1)
            height = height + jnp.any(level).astype(jnp.int32)
        return height, jnp.sum(on_plat).astype(jnp.int32)

    def nothing_grasped(self, state: State) -> jax.Array:
        return ~self.is_grasped(state, self.target_geoms)


def sample_blocks(key: jax.Array, p_xy: jax.Array) -> jax.Array:
    """(8, 2) block centres: in [-BLOCK_RANGE, BLOCK_RANGE]^2, BLOCK_SEP apart, PLAT_SEP from the platform."""
    return sample_separated(key, N_BLOCKS, (-BLOCK_RANGE,) * 2, (BLOCK_RANGE,) * 2, BLOCK_SEP, tries=96,
                            fixed=p_xy[None], fixed_dist=PLAT_SEP)


class StackBlocks(BlocksScene):
    """``stack_blocks``: "stack {N} {colour} blocks" (see the module docstring)."""

    name = "stack_blocks"
    num_expert_keyframes = 6 * N_TARGET  # 24 <= WorldConfig.episode_length

    def in_target_region(self, state: State) -> jax.Array:
        height, n_on = self.tower_height(state)
        n = state.info["count"]
        return (height == n) & (n_on == n)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.nothing_grasped(state)

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        v = state.variation if variation is None else jnp.asarray(variation, jnp.int32)
        right_colour = (v % N_COLOURS) == state.info["target"]
        n = 2 + v // N_COLOURS
        pos = self.block_pos(state)
        yaws = quat_yaw(state.data.xquat[self.block_bodies])
        c, p_yaw = self.platform_pose(state)
        # candidate slots: the target blocks, or (another colour) the distractors; nearest to the platform first
        cand = jnp.where(right_colour, jnp.arange(N_TARGET), jnp.arange(N_TARGET, N_BLOCKS))
        d = jnp.linalg.norm(pos[cand, :2] - c, axis=-1)
        order = cand[jnp.argsort(d)]
        grasp_z = HALF + GRASP_DZ
        obs_r = jnp.concatenate([jnp.full((N_BLOCKS,), CORNER), jnp.array([PLAT_CORNER])])
        obs_top = jnp.concatenate([jnp.full((N_BLOCKS,), BLOCK), jnp.array([PLAT_TOP])])
        up = jnp.array([c[0], c[1], LIFT_Z + HOVER_DZ])
        down = jnp.array([c[0], c[1], LIFT_Z])

        def slot(i):
            """The pick-and-place of slot i (6,) and its place yaw ()."""
            j = order[i]
            # obstacles: every other block (the grasped one sent far away) and the platform
            far = jnp.where((jnp.arange(N_BLOCKS) == j)[:, None], 10.0, pos[:, :2])
            obs_xy = jnp.concatenate([far, c[None]], 0)
            g_yaw, _ = best_yaw(pos[j, :2], grasp_z, obs_xy, obs_r, obs_top, square_grasp_yaws(yaws[j]),
                                penalty=SQUARE_OFFSET_PENALTY)
            place_yaw = g_yaw + fold_quarter(p_yaw - g_yaw)
            place_z = PLAT_TOP + i * BLOCK + HALF + GRASP_DZ + DROP_DZ
            pp = pick_and_place(pos[j, :2], grasp_z, g_yaw, c, place_z, place_yaw, lift_z=LIFT_Z,
                                transport_yaw=g_yaw)
            return pp, place_yaw

        pp, place_yaw = jax.vmap(slot)(jnp.arange(N_TARGET))  # (4, 6) keyframes, (4,) yaws
        last_yaw = place_yaw[n - 1]  # hover moves keep the last used slot's place yaw
        hover = keyframes([(up if k % 2 == 0 else down, last_yaw, True, False) for k in range(6)])
        use = jnp.arange(N_TARGET) < n
        out = jax.tree.map(lambda a, b: jnp.where(use.reshape((-1,) + (1,) * (a.ndim - 1)), a, b[None]), pp, hover)
        return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)
