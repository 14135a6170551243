"""Grasp search for the scripted experts: the open gripper's footprint and the top-down yaw that clears obstacles.

A *top-down* gripper pose has the TCP's approach axis (+z) along world -z; its yaw ``psi`` is the angle of the TCP's
x axis (the pads' width direction) in the table plane, so the fingers open along the world direction
``psi + 90 deg``. A parallel gripper is symmetric under a half turn, so every yaw is folded into (-pi/2, pi/2].
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene as S
from envs.tasks.layout import to_local

# Gripper footprint (half extents in the TCP frame's x, y) for clearance checks: the palm, and the open pads.
PALM_FOOT = (S.PALM_HALF[0], S.PALM_HALF[1])
PADS_FOOT = (S.PAD_HALF[0], S.FINGER_TRAVEL + 2 * S.PAD_HALF[1])
# World height of the palm's underside above the TCP of a top-down gripper (m).
PALM_ABOVE_TCP = -(S.PALM_Z + S.PALM_HALF[2])  # 0.03
FINGERTIP_BELOW_TCP = S.PAD_Z + S.PAD_HALF[2]  # 0.01

SQUARE_OFFSETS_DEG = (0.0, -15.0, 15.0)
# A grasp 15 deg off a square's flats must be one 5 mm clearance bin better than an aligned one to be chosen
# (pads closing on an edge push the object round; aligned grasps are the clean case).
SQUARE_OFFSET_PENALTY = np.abs(np.asarray(SQUARE_OFFSETS_DEG * 2, np.float32)) / 15.0 * 1.01


def fold_yaw(yaw: jax.Array) -> jax.Array:
    """Fold a gripper yaw into (-pi/2, pi/2] (a parallel gripper is symmetric under a half turn)."""
    return jnp.pi / 2 - jnp.mod(jnp.pi / 2 - yaw, jnp.pi)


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
