"""The tabletop's camera rigs: the policy's front camera, its view-shifted copies, the pretraining ring and the
held-out evaluation cameras, built and validated in numpy (docs/CONTRACTS.md §3-§4).

A rig is ``gem3d_jax.geometry.Rig(K (V,3,3), cam2world (V,4,4))`` (re-exported here with ``validate_rig`` and
``validate_resolution``): OpenCV pinhole cameras, x right, y down, z forward, pixel (row i, column j) at the image
point (j + 0.5, i + 0.5), depth = metric z-depth. Rigs made by the constructors here are validated before anything
is compiled; ``Rig.validate`` does the same for rigs built by hand.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from envs import workspace
from gem3d_jax.geometry.camera import Rig, validate_resolution, validate_rig

__all__ = [
    "Rig", "validate_rig", "validate_resolution", "intrinsics", "look_at", "make_rig", "ring_rig", "surround_rig",
    "novel_rig", "front_eye", "shifted_front_pose", "front_rig", "shifted_front_rigs", "sample_shift_azimuths",
    "view_directions", "min_angular_separation_deg", "named_rig", "RIGS", "SHIFT_LEVELS",
    "MIN_NOVEL_SEPARATION_DEG",
]

# A supervision camera and an evaluation camera must be at least this far apart (angle between
# their directions as seen from the look-at point), so that held-out views are really novel.
MIN_NOVEL_SEPARATION_DEG = 5.0

SHIFT_LEVELS = {
    # level: (min |azimuth|, max |azimuth|) in degrees; the sign is drawn at random.
    "none": (0.0, 0.0),
    "moderate": (0.0, 30.0),
    "large": (60.0, 90.0),
}


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(3,3) K of a centred pinhole camera with vertical field of view ``fovy_deg`` (square pixels)."""
    validate_resolution(height, width)
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], np.float64)


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4,4) OpenCV cam2world of a camera at ``eye`` looking at ``target`` (image 'up' towards ``up``)."""
    eye = np.asarray(eye, np.float64)
    target = np.asarray(target, np.float64)
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError(f"look_at: eye {eye.tolist()} coincides with target")
    z = z / n
    up = np.asarray(up, np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)  # image down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _spherical(azimuth_deg: float, elevation_deg: float, radius: float, centre) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    c = np.asarray(centre, np.float64)
    return c + radius * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def make_rig(cam2worlds: Sequence[np.ndarray], height: int, width: int, fovy_deg: float) -> Rig:
    K = intrinsics(fovy_deg, height, width)
    c2w = np.stack([np.asarray(c, np.float64) for c in cam2worlds])
    Ks = np.repeat(K[None], len(c2w), axis=0)
    validate_rig(Ks, c2w)
    return Rig(K=jnp.asarray(Ks, jnp.float32), cam2world=jnp.asarray(c2w, jnp.float32))


def ring_rig(
    num_views: int,
    height: int,
    width: int,
    *,
    radius: float = 1.0,
    elevation_deg: float | Sequence[float] = 45.0,
    azimuth_offset_deg: float = 0.0,
    fovy_deg: float = 45.0,
    centre: Sequence[float] = workspace.WORKSPACE_CENTRE,
) -> Rig:
    """``num_views`` cameras evenly spaced in azimuth around ``centre``, all looking at it.

    ``elevation_deg`` may be a sequence, cycled over the cameras (e.g. two interleaved rings).
    Azimuth 0 is the +x axis (the ``front`` camera's side), increasing counter-clockwise seen from above.
    """
    if num_views <= 0:
        raise ValueError(f"num_views must be positive, got {num_views}")
    elevs = [elevation_deg] if np.isscalar(elevation_deg) else list(elevation_deg)
    poses = []
    for i in range(num_views):
        az = azimuth_offset_deg + 360.0 * i / num_views
        eye = _spherical(az, elevs[i % len(elevs)], radius, centre)
        poses.append(look_at(eye, centre))
    return make_rig(poses, height, width, fovy_deg)


# The pretraining supervision ring and the held-out evaluation cameras. The 18 novel cameras are
# interleaved on two rings at 25 and 65 degrees elevation (the supervision ring is at 45), so every
# one of them is >= 20 degrees from every supervision camera (tests/test_cameras.py checks >= 5).
SURROUND_ELEVATION_DEG = 45.0
NOVEL_ELEVATIONS_DEG = (25.0, 65.0)
RING_RADIUS = 1.0


def surround_rig(height: int, width: int, num_views: int = 8) -> Rig:
    """The N (default 8) surrounding supervision cameras."""
    return ring_rig(num_views, height, width, radius=RING_RADIUS, elevation_deg=SURROUND_ELEVATION_DEG)


def novel_rig(height: int, width: int, num_views: int = 18) -> Rig:
    """Held-out evaluation cameras (18 by default), none within 5 degrees of a supervision camera."""
    return ring_rig(
        num_views, height, width, radius=RING_RADIUS, elevation_deg=NOVEL_ELEVATIONS_DEG, azimuth_offset_deg=10.0
    )


# The policy camera: opposite the robot base, looking at the workspace centre.
FRONT_AZIMUTH_DEG = 0.0
FRONT_ELEVATION_DEG = 40.0
FRONT_DISTANCE = 1.0
FRONT_FOVY_DEG = 45.0


def front_eye() -> np.ndarray:
    return _spherical(FRONT_AZIMUTH_DEG, FRONT_ELEVATION_DEG, FRONT_DISTANCE, workspace.WORKSPACE_CENTRE)


def shifted_front_pose(azimuth_deg: float) -> np.ndarray:
    """(4,4) cam2world of the front camera rotated by ``azimuth_deg`` about the vertical axis through
    ``workspace.ROBOT_BASE``, keeping its height and re-aimed at the workspace centre (docs/CONTRACTS.md §4)."""
    base = np.asarray(workspace.ROBOT_BASE, np.float64)
    a = math.radians(azimuth_deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    eye = base + Rz @ (front_eye() - base)
    return look_at(eye, workspace.WORKSPACE_CENTRE)


def front_rig(height: int, width: int, azimuth_deg: float = 0.0) -> Rig:
    """The single policy camera (``azimuth_deg`` != 0: the view-shifted front camera)."""
    return make_rig([shifted_front_pose(azimuth_deg)], height, width, FRONT_FOVY_DEG)


def shifted_front_rigs(azimuths_deg: Sequence[float], height: int, width: int) -> Rig:
    """A batch of shifted front cameras, one per azimuth: K (B,1,3,3), cam2world (B,1,4,4),
    i.e. a rig per episode, for a vmapped evaluation rollout."""
    rigs = [front_rig(height, width, float(a)) for a in azimuths_deg]
    return Rig(K=jnp.stack([r.K for r in rigs]), cam2world=jnp.stack([r.cam2world for r in rigs]))


def sample_shift_azimuths(rng: np.random.Generator | int, level: str, n: int) -> np.ndarray:
    """``n`` azimuths (degrees) for a shift level: uniform magnitude in the level's range, random sign.

    none: all 0; moderate: |a| in [0, 30]; large: |a| in [60, 90]. Seeded numpy (not jax) so
    an evaluation protocol is reproducible and independent of device.
    """
    if level not in SHIFT_LEVELS:
        raise ValueError(f"unknown shift level {level!r}; choose one of {sorted(SHIFT_LEVELS)}")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    lo, hi = SHIFT_LEVELS[level]
    mag = rng.uniform(lo, hi, size=n)
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    return (mag * sign) if hi > 0 else np.zeros(n)


def view_directions(rig: Rig, centre: Sequence[float] = workspace.WORKSPACE_CENTRE) -> np.ndarray:
    """(V,3) unit vectors from ``centre`` to each camera centre."""
    eyes = np.asarray(rig.cam2world)[:, :3, 3] - np.asarray(centre)[None]
    return eyes / np.linalg.norm(eyes, axis=-1, keepdims=True)


def min_angular_separation_deg(a: Rig, b: Rig) -> float:
    """Smallest angle (degrees) between any camera of ``a`` and any of ``b`` seen from the workspace centre."""
    da, db = view_directions(a), view_directions(b)
    cos = np.clip(da @ db.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.max())))


RIGS = ("front", "surround8", "novel18")


def named_rig(name: str, height: int, width: int) -> Rig:
    """'front' (1 view), 'surround8' (the 8 supervision views + front, 9 views, front last), 'novel18'."""
    if name == "front":
        return front_rig(height, width)
    if name == "surround8":
        return Rig.concat([surround_rig(height, width, 8), front_rig(height, width)])
    if name == "novel18":
        return novel_rig(height, width, 18)
    raise ValueError(f"unknown rig {name!r}; choose one of {list(RIGS)}")
