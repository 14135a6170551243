"""Layouts and regions of the task scenes: RLBench's colours, table-plane frames, region tests and spawn sampling.

Frames: world z up, metres, table top at z = 0 (``envs.workspace``, docs/CONTRACTS.md §1). A fixture's table-plane
frame has its origin at the fixture's centre and is rotated by the fixture's yaw.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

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


# ----------------------------------------------------------------------------------------------- table-plane frames
def rot2(yaw: jax.Array) -> jax.Array:
    """(2, 2) rotation matrix of ``yaw`` (rad)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def to_local(p_xy: jax.Array, origin_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """World table-plane point(s) (..., 2) into the frame at ``origin_xy`` (2,) rotated by ``yaw`` (rad)."""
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
