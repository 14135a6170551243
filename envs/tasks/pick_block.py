"""``pick_block``: one block on the table at a random position and yaw. The world's smoke task.

Used by the controller's pick-and-lift test and the README demo (no language variations; it is not one
of the paper's tasks). Success: the block's centre is at least 5 cm above its resting height while the
gripper holds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import scene as S
from envs.world import KeyframeAction, State, TabletopEnv

BLOCK_HALF = 0.025
SPAWN_XY = 0.15  # block centre within +-15 cm of the table centre
LIFT = 0.10


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def top_down_quat(yaw: jax.Array) -> jax.Array:
    """Gripper pointing down (z along world -z), fingers opening along the world direction yaw + 90 deg."""
    down = jnp.asarray(S.DOWN_QUAT, jnp.float32)
    from envs.world import quat_mul

    return quat_mul(yaw_quat(yaw), down)


class PickBlock(TabletopEnv):
    name = "pick_block"
    num_variations = 1

    def build_scene(self, b: S.SceneBuilder) -> None:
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

    def block_pose(self, state: State):
        b = self.body_id("block")
        return state.data.xpos[b], state.data.xquat[b]

    def pick_keyframes(self, state: State) -> KeyframeAction:
        """Pre-grasp, grasp (close), lift: (3,) keyframes computed from the block's pose."""
        pos, quat = self.block_pose(state)
        # Block yaw from its quaternion; grasp across the faces (fingers along a face normal).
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

    def instruction(self, variation: int = 0) -> str:
        return "pick up the red block"

    def expert_keyframes(self, state: State, variation=None) -> KeyframeAction:
        return self.pick_keyframes(state)

    def success(self, state: State) -> jax.Array:
        pos, _ = self.block_pose(state)
        return (pos[2] > BLOCK_HALF + 0.05) & self.is_grasped(state, self.geom_id("block"))
