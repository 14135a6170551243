"""View shifts of the policy camera: the paper's azimuth shift, and elevation and distance shifts beyond it.

Definitions (angles in degrees, distances in metres; ``c`` = ``workspace.WORKSPACE_CENTRE``, the look-at point of
every rig; ``b`` = ``workspace.ROBOT_BASE``). The unshifted front camera sits at azimuth 0, elevation 40 deg and
distance 1 m as seen from ``c``, looking at ``c`` (``envs.cameras.front_eye``).

- **azimuth** ``a`` (the paper's view shift, ``envs.cameras.shifted_front_pose``): the eye rotated by ``a`` about the
  vertical axis through ``b``, its height kept, re-aimed at ``c``; positive = counter-clockwise seen from above.
- **elevation** ``e``: the eye moved along its vertical great circle on the sphere about ``c`` (look-at point and
  distance to ``c`` kept), so that its elevation seen from ``c`` becomes ``40 + e``; positive = higher. The shifted
  elevation must lie strictly between 0 and 89 deg (the camera stays above the look-at point and off the zenith,
  where "image up" is undefined).
- **distance** ``d``: the eye moved along the viewing ray (direction from ``c`` kept), so that its distance to ``c``
  becomes ``1 + d``; positive = farther. The shifted distance must be at least ``MIN_DISTANCE``.
- **combined** ``(a, e, d)``: elevation and distance first (about ``c``), then the azimuth rotation about ``b``. With
  ``e = d = 0`` this is exactly the paper's shift; with ``a = 0`` exactly the elevation / distance shift.

Intrinsics never change (``envs.cameras.FRONT_FOVY_DEG``). Everything here is numpy, validated by
``envs.cameras.make_rig`` before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from envs import cameras, workspace
from envs.cameras import Rig
from gem3d_jax.errors import ConfigError

__all__ = ["ViewShift", "MIN_DISTANCE", "MAX_ELEVATION_DEG", "shifted_eye", "shifted_pose", "shifted_rig",
           "shifted_rigs", "front_spherical"]

MIN_DISTANCE = 0.3  # metres from the look-at point: closer and the workspace leaves the image
MAX_ELEVATION_DEG = 89.0


@dataclasses.dataclass(frozen=True)
class ViewShift:
    """One camera shift relative to the front camera: azimuth about the robot base (deg), elevation about the
    look-at point (deg, + = higher), distance along the viewing ray (m, + = farther)."""

    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    distance_m: float = 0.0

    def label(self) -> str:
        parts = [f"az {self.azimuth_deg:+g}"]
        if self.elevation_deg:
            parts.append(f"el {self.elevation_deg:+g}")
        if self.distance_m:
            parts.append(f"dist {self.distance_m:+g} m")
        return ", ".join(parts)


def front_spherical() -> tuple[float, float, float]:
    """(azimuth deg, elevation deg, distance m) of the unshifted front eye as seen from the look-at point."""
    v = cameras.front_eye() - np.asarray(workspace.WORKSPACE_CENTRE, np.float64)
    r = float(np.linalg.norm(v))
    return math.degrees(math.atan2(v[1], v[0])), math.degrees(math.asin(v[2] / r)), r


def _check(shift: ViewShift) -> tuple[float, float, float]:
    az0, el0, r0 = front_spherical()
    for name, v in (("azimuth_deg", shift.azimuth_deg), ("elevation_deg", shift.elevation_deg),
                    ("distance_m", shift.distance_m)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not math.isfinite(float(v)):
            raise ConfigError(name, v, "must be a finite number")
    el, r = el0 + float(shift.elevation_deg), r0 + float(shift.distance_m)
    if not 0.0 < el < MAX_ELEVATION_DEG:
        raise ConfigError("elevation_deg", shift.elevation_deg,
                          f"must be in ({-el0:g}, {MAX_ELEVATION_DEG - el0:g}) degrees: the shifted front camera "
                          f"would be at {el:g} deg elevation, outside (0, {MAX_ELEVATION_DEG:g})")
    if r < MIN_DISTANCE:
        raise ConfigError("distance_m", shift.distance_m,
                          f"must be >= {MIN_DISTANCE - r0:+g} m: the shifted front camera would be {r:g} m from the "
                          f"look-at point, nearer than {MIN_DISTANCE} m")
    return az0, el, r


def shifted_eye(shift: ViewShift) -> np.ndarray:
    """(3,) world position of the shifted front camera (see the module docstring for the order of the moves)."""
    az0, el, r = _check(shift)
    c = np.asarray(workspace.WORKSPACE_CENTRE, np.float64)
    a0, e = math.radians(az0), math.radians(el)
    eye = c + r * np.array([math.cos(e) * math.cos(a0), math.cos(e) * math.sin(a0), math.sin(e)])
    base = np.asarray(workspace.ROBOT_BASE, np.float64)
    a = math.radians(float(shift.azimuth_deg))
    Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return base + Rz @ (eye - base)


def shifted_pose(shift: ViewShift) -> np.ndarray:
    """(4,4) OpenCV cam2world of the shifted front camera, looking at the workspace centre."""
    return cameras.look_at(shifted_eye(shift), workspace.WORKSPACE_CENTRE)


def shifted_rig(shift: ViewShift, height: int, width: int) -> Rig:
    """One shifted front camera: K (1,3,3), cam2world (1,4,4)."""
    return cameras.make_rig([shifted_pose(shift)], height, width, cameras.FRONT_FOVY_DEG)


def shifted_rigs(azimuths_deg: Sequence[float], height: int, width: int, *, elevation_deg: float = 0.0,
                 distance_m: float = 0.0) -> Rig:
    """A rig per episode, for a vmapped rollout: K (B,1,3,3), cam2world (B,1,4,4), one per azimuth, all with the
    same elevation and distance shift (the layout of ``envs.cameras.shifted_front_rigs``)."""
    rigs = [shifted_rig(ViewShift(float(a), elevation_deg, distance_m), height, width) for a in azimuths_deg]
    return Rig(K=jnp.stack([r.K for r in rigs]), cam2world=jnp.stack([r.cam2world for r in rigs]))
