"""Camera rigs as data: ``Rig(K (V, 3, 3), cam2world (V, 4, 4))`` and its validation.

Convention (used by every module of the project: the ray caster, the back-projection, the splatting kernel):
OpenCV pinhole cameras, camera axes x right, y down, z forward (the viewing direction). ``cam2world`` maps
homogeneous camera coordinates to world coordinates; its rotation columns are the camera's x, y, z axes in the
world frame. Pixel (row i, column j) samples the continuous image point (u, v) = (j + 0.5, i + 0.5), so a camera of
width W with a centred principal point has cx = W / 2. A camera point (x, y, z) projects to u = fx x / z + cx,
v = fy y / z + cy. Depth is metric z-depth (distance along the camera's z axis), not ray length.

A rig is a pytree, so a new rig (more cameras, shifted cameras, other intrinsics) needs no recompilation of
anything that takes a rig of the same number of views. The rig builders of the tabletop (front, surround, novel
and shifted cameras) are in ``envs.cameras``; ``validate_rig`` checks a rig in numpy before anything is compiled.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gem3d_jax.geometry.se3 import invert_transform

__all__ = ["Rig", "validate_rig", "validate_resolution"]


@struct.dataclass
class Rig:
    """V pinhole cameras. K: (V, 3, 3) intrinsics in pixels; cam2world: (V, 4, 4) OpenCV-convention poses (metres).
    Leading batch axes (B, V, ...) hold one rig per scene."""

    K: jax.Array
    cam2world: jax.Array

    @property
    def num_views(self) -> int:
        return self.K.shape[-3]

    def world2cam(self) -> jax.Array:
        """(..., V, 4, 4) inverse of cam2world (rigid inverse: R^T, -R^T t)."""
        return invert_transform(self.cam2world)

    def __getitem__(self, idx) -> "Rig":
        """Select views: ``rig[2]`` keeps a leading view axis of 1, ``rig[1:3]`` two views."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        return Rig(K=self.K[idx], cam2world=self.cam2world[idx])

    @staticmethod
    def concat(rigs: Sequence["Rig"]) -> "Rig":
        """The views of ``rigs`` one after the other (along the view axis)."""
        return Rig(K=jnp.concatenate([r.K for r in rigs], 0), cam2world=jnp.concatenate([r.cam2world for r in rigs], 0))

    def validate(self, atol: float = 1e-4) -> "Rig":
        """Checks shapes, orthonormal right-handed rotations and positive focal lengths (numpy; raises ValueError)."""
        validate_rig(np.asarray(self.K), np.asarray(self.cam2world), atol=atol)
        return self


def validate_rig(K: np.ndarray, cam2world: np.ndarray, atol: float = 1e-4) -> None:
    """Raises ValueError naming the offending camera and value if K (V, 3, 3), cam2world (V, 4, 4) is not a valid
    pinhole rig (shapes, finiteness, positive focal lengths, orthonormal right-handed rotations, last row 0 0 0 1)."""
    K = np.asarray(K)
    cam2world = np.asarray(cam2world)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must have shape (V, 3, 3), got {K.shape}")
    if cam2world.ndim != 3 or cam2world.shape[1:] != (4, 4):
        raise ValueError(f"cam2world must have shape (V, 4, 4), got {cam2world.shape}")
    if K.shape[0] != cam2world.shape[0]:
        raise ValueError(f"K has {K.shape[0]} views but cam2world has {cam2world.shape[0]}")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(cam2world))):
        raise ValueError("rig contains NaN or Inf")
    for v in range(K.shape[0]):
        fx, fy = K[v, 0, 0], K[v, 1, 1]
        if not (fx > 0 and fy > 0):
            raise ValueError(f"camera {v}: focal lengths must be positive, got fx={fx}, fy={fy}")
        R = cam2world[v, :3, :3]
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > atol:
            raise ValueError(f"camera {v}: cam2world rotation is not orthonormal (max |R^T R - I| = {err:.3g}): "
                             f"{R.tolist()}")
        det = np.linalg.det(R)
        if det < 0:
            raise ValueError(f"camera {v}: cam2world rotation is a reflection (det = {det:.3f})")
        if np.abs(cam2world[v, 3] - np.array([0, 0, 0, 1])).max() > atol:
            raise ValueError(f"camera {v}: last row of cam2world must be [0, 0, 0, 1], got {cam2world[v, 3].tolist()}")


def validate_resolution(height: int, width: int) -> None:
    """Raises ValueError for a non-positive or non-integer image size."""
    for name, val in (("height", height), ("width", width)):
        if not isinstance(val, (int, np.integer)) or isinstance(val, bool) or val <= 0:
            raise ValueError(f"image {name} must be a positive integer, got {val!r}")
