"""Keyframes of the scripted experts: top-down keyframe rows, the pick-and-place sequence shared by the grill, jars
and phone experts, and random keyframes (the negative-test baseline).

A keyframe row is ``(pos (3,) TCP position in metres, yaw () top-down gripper yaw in radians, gripper_open bool,
ignore_collisions bool)`` (docs/CONTRACTS.md §5); positions are clipped into the workspace box shrunk by
``BOUNDS_MARGIN``.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import workspace
from envs.world import KeyframeAction
from gem3d_jax.geometry.quaternion import euler_xyz_to_quat, quat_multiply, top_down_quat

# Keyframe positions are clipped to SCENE_BOUNDS shrunk by this margin (m).
BOUNDS_MARGIN = 0.01
APPROACH_DZ = 0.10  # the pre-grasp keyframe is this far above the grasp (m)


def clip_to_bounds(p: jax.Array, margin: float = BOUNDS_MARGIN) -> jax.Array:
    """Clip positions (..., 3) into SCENE_BOUNDS shrunk by ``margin`` (m)."""
    b = workspace.bounds_array()
    return jnp.clip(p, jnp.asarray(b[0] + margin), jnp.asarray(b[1] - margin))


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


def pick_and_place(
    pick_xy: jax.Array,
    grasp_z: jax.Array,
    grasp_yaw: jax.Array,
    place_xy: jax.Array,
    place_z: jax.Array,
    place_yaw: jax.Array,
    *,
    lift_z: float,
    transport_yaw: jax.Array | None = None,
) -> KeyframeAction:
    """The 6 top-down keyframes of picking an object at ``pick_xy`` (2,) and putting it down at ``place_xy`` (2,):

    1. pre-grasp: ``APPROACH_DZ`` above the grasp, open;  2. grasp at TCP height ``grasp_z``: close (collisions
    ignored);  3. lift to ``lift_z``;  4. transport at ``lift_z`` over the place spot (yaw ``transport_yaw``,
    default ``place_yaw``);  5. lower to TCP height ``place_z`` and release (collisions ignored);  6. retreat
    straight up to ``lift_z``. Yaws in radians, heights in metres (world z).
    """
    p3 = jnp.array([pick_xy[0], pick_xy[1], 0.0])
    s3 = jnp.array([place_xy[0], place_xy[1], 0.0])
    carry_yaw = place_yaw if transport_yaw is None else transport_yaw
    return keyframes(
        [
            (p3 + jnp.array([0, 0, grasp_z + APPROACH_DZ]), grasp_yaw, True, False),  # pre-grasp
            (p3 + jnp.array([0, 0, grasp_z]), grasp_yaw, False, True),  # grasp
            (p3 + jnp.array([0, 0, lift_z]), grasp_yaw, False, False),  # lift
            (s3 + jnp.array([0, 0, lift_z]), carry_yaw, False, False),  # transport
            (s3 + jnp.array([0, 0, place_z]), place_yaw, True, True),  # place and release
            (s3 + jnp.array([0, 0, lift_z]), place_yaw, True, False),  # retreat
        ]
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
    tilt_q = euler_xyz_to_quat(jnp.stack([tilt, jnp.zeros_like(tilt), jnp.zeros_like(tilt)], -1))  # about TCP x
    quat = quat_multiply(top_down_quat(yaw), tilt_q)
    grip = jax.random.bernoulli(kg, 0.5, (n,))
    idx = jnp.minimum(jnp.arange(k), n - 1)
    return KeyframeAction.create(pos[idx], quat[idx], grip[idx], jnp.zeros(k, bool))
