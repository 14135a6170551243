"""``pick_block``: one block on the table at a random position and yaw. The world's smoke task.

Used by the controller's pick-and-lift test, the keyframe tests and the physics benchmark (one variation, "pick
up the block"; it is not one of the paper's tasks). Its physics is the world's plain one: MuJoCo's default impratio
and no contact budget, the timing baseline of the paper's scenes. Success: the block's centre is at least 5 cm
above its resting height while the gripper holds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import scene as S
from envs.tasks.base import TaskEnv
from envs.world import KeyframeAction, State
from gem3d_jax.geometry.quaternion import top_down_quat, yaw_quat

BLOCK_HALF = 0.025
SPAWN_XY = 0.15  # block centre within +-15 cm of the table centre
LIFT = 0.10


class PickBlock(TaskEnv):
    """A red 5 cm block; the expert's 3 keyframes are pre-grasp, grasp (close), lift."""

    name = "pick_block"
    num_variations = 1
    num_expert_keyframes = 3
    impratio = 1.0
    max_contact_points = None
    max_geom_pairs = None

    def add_scene(self, b: S.SceneBuilder) -> None:
        h = BLOCK_HALF
        b.add_body(
            f"""<body name="block" pos="0 0 {h}"><freejoint name="block_free"/>
            {S.geom("block", "box", (h, h, h), rgba=(0.85, 0.2, 0.2, 1), mass=0.1, friction=(1.0, 0.01, 0.0002))}
            </body>"""
        )

    def sample_layout(self, key, variation):
        k1, k2 = jax.random.split(key)
        xy = jax.random.uniform(k1, (2,), minval=-SPAWN_XY, maxval=SPAWN_XY)
        yaw = jax.random.uniform(k2, (), minval=-jnp.pi, maxval=jnp.pi)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        a = self.body_qpos("block")
        qpos = qpos.at[a : a + 3].set(jnp.array([xy[0], xy[1], BLOCK_HALF]))
        qpos = qpos.at[a + 3 : a + 7].set(yaw_quat(yaw))
        return qpos, {"yaw": yaw}

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        return "pick up the block"

    def block_pose(self, state: State) -> tuple[jax.Array, jax.Array]:
        """The block's centre (3,) and wxyz quaternion (4,)."""
        b = self.body_id("block")
        return state.data.xpos[b], state.data.xquat[b]

    def pick_keyframes(self, state: State) -> KeyframeAction:
        """Pre-grasp, grasp (close), lift: (3,) keyframes computed from the block's pose."""
        pos, quat = self.block_pose(state)
        # Block yaw from its quaternion (exact while it rests flat); grasp across two faces.
        yaw = 2.0 * jnp.arctan2(quat[3], quat[0])
        q = top_down_quat(yaw)
        above = pos + jnp.array([0.0, 0.0, 0.12])
        grasp = pos + jnp.array([0.0, 0.0, 0.005])
        lift = pos + jnp.array([0.0, 0.0, LIFT + 0.005])
        return KeyframeAction.create(
            pos=jnp.stack([above, grasp, lift]),
            quat=jnp.stack([q, q, q]),
            gripper_open=jnp.array([True, False, False]),
            ignore_collisions=jnp.array([False, False, False]),
        )

    def in_target_region(self, state: State) -> jax.Array:
        return self.block_pose(state)[0][2] > BLOCK_HALF + 0.05

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        return self.pick_keyframes(state)

    def success(self, state: State) -> jax.Array:
        return self.in_target_region(state) & self.is_grasped(state, self.geom_id("block"))
