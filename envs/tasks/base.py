"""``TaskEnv``: the task interface (instructions, success, scripted expert, contact budget) on top of
``envs.world.TabletopEnv``.

A task subclass sets ``name``, ``num_variations``, ``num_expert_keyframes`` (and ``scene_name`` for the paper's
tasks) and implements the abstract methods: ``add_scene`` (its MJCF bodies), ``sample_layout`` (inherited default:
the model's qpos0), ``instruction_for``, ``in_target_region``, ``success`` and ``expert_keyframes``. Tasks of one
scene build the identical MJCF, so their compiled physics is one program.

Per-episode colours (jar colours are the variation): geom colours are a *model* field of MuJoCo, and a batch of
scenes shares one model. The colours of each scene therefore live in ``state.info`` and a task overrides
``TabletopEnv.geom_rgba(state) -> (ngeom, 4)``, the per-scene colour table that ``env.render`` passes to the ray
caster and that episodes store (tasks without per-episode colours keep the model's table).
"""

from __future__ import annotations

import abc

import jax

from envs import scene as S
from envs.world import KeyframeAction, State, TabletopEnv
from gem3d_jax.geometry.quaternion import yaw_quat


class TaskEnv(TabletopEnv, abc.ABC):
    """A task: a TabletopEnv plus instructions, expert keyframes, success and the scene's contact budget."""

    num_expert_keyframes: int = 0
    scene_name: str = ""
    # Raised by one whenever a task's scripted expert changes the keyframes it gives for the same layout. Episodes
    # record it (``expert_version``) and experiments.prepare refuses a data folder of another version, so demos of an
    # older expert are never mixed with, or silently reused for, a newer one.
    expert_version: int = 1
    # MuJoCo's friction-to-normal impedance ratio (option/impratio; MuJoCo's default is 1). Soft friction lets a
    # grasped object creep down between the pads under its weight (measured in MJX at impratio 1: lids turned
    # edge-on within one transport, 1 in 3 close_jar episodes failed); impratio 3 stiffens friction 3x and stops
    # it. impratio 10 made MJX blow up (NaN) when a pad closed on a lid's edge.
    impratio: float = 3.0
    # MJX-JAX contact budget (MJCF custom numerics, docs/ARCHITECTURE.md §5.3): ``max_geom_pairs`` runs each
    # collision function only on the k pairs of its group (same geom types and condim) whose bounding spheres are
    # nearest, and ``max_contact_points`` passes only the k deepest contacts of each condim group to the solver.
    # Without them every candidate pair is collided and every box pair adds 4 contacts to the solver at every
    # step; with them (and two excluded pairs) the jars scene ran 4x faster on CPU (measured against pick_block in
    # one process). Scenes set limits above the most contacts they hold at once: counted in CPU MuJoCo over expert
    # episodes (which makes up to 8 contacts per box pair, MJX 4): at most 4 touching pairs in every scene, and
    # 24 / 16 / 8 / 12 contacts in the jars / grill / tap / phone scenes. ``max_geom_pairs`` ranks pairs by
    # bounding-sphere distance, so it is only safe among small geoms: a big fixture (grill, tap base) overlaps the
    # spheres of everything near it and crowds the touching pair out (measured: meat_off_grill fell to 8/16 at
    # k = 6); only the jars scene uses it.
    max_contact_points: int | None = 16
    max_geom_pairs: int | None = None

    # --------------------------------------------------------------- scene
    def build_scene(self, b: S.SceneBuilder) -> None:
        """The scene (``add_scene``) with this task's impratio and contact budget."""
        self.add_scene(b)
        b.impratio = float(self.impratio)
        nums = {"max_contact_points": self.max_contact_points, "max_geom_pairs": self.max_geom_pairs}
        b.custom_numerics.update({k: int(v) for k, v in nums.items() if v is not None})

    @abc.abstractmethod
    def add_scene(self, b: S.SceneBuilder) -> None:
        """Add the task's bodies, meshes and contact excludes to the builder (the table and gripper are there)."""

    def scene_xml(self) -> str:
        """The MJCF text of this task's scene (tasks of one scene return the identical string)."""
        b = S.SceneBuilder(timestep=self.config.sim_dt)
        self.build_scene(b)
        return b.xml()

    # --------------------------------------------------------------- language
    @classmethod
    @abc.abstractmethod
    def instruction_for(cls, variation: int) -> str:
        """The instruction of a (valid) variation (no env needs to be built)."""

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

    # --------------------------------------------------------------- success and expert
    @abc.abstractmethod
    def in_target_region(self, state: State) -> jax.Array:
        """() bool: the region (or joint) part of ``success``, without the nothing-grasped condition."""

    @abc.abstractmethod
    def success(self, state: State) -> jax.Array:
        """() bool: the task is solved in ``state``."""

    @abc.abstractmethod
    def expert_keyframes(self, state: State, variation: jax.Array | None = None) -> KeyframeAction:
        """(K,)-stacked keyframes of the scripted expert for ``variation`` (default: the state's),
        K = ``num_expert_keyframes``."""

    # --------------------------------------------------------------- qpos helpers
    def set_free(self, qpos: jax.Array, body: str, pos: jax.Array, yaw: jax.Array) -> jax.Array:
        """Write a free body's position (3,) and yaw (rad, about z) into qpos (nq,)."""
        a = self.body_qpos(body)
        return qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(yaw_quat(yaw))

    def set_joint(self, qpos: jax.Array, joint: str, value: jax.Array) -> jax.Array:
        """Write a 1-dof joint's value into qpos (nq,)."""
        a = self.joint_qpos(joint)
        return qpos.at[a].set(value)
