"""The axis-aligned box type of the project: scene bounds, workspace crops, voxel grids (numpy only, no jax).

A box is written in two ways, and this module is the one place that converts between them:

* flat: 6 numbers ``(x0, y0, z0, x1, y1, z1)`` in metres (what configs store and ``config.json`` holds);
* array: a (2, 3) float32 array, row 0 the minimum corner, row 1 the maximum (what the geometry functions take:
  voxelisers, trilinear sampling, ``in_bounds``, the policy's labels).

``Bounds`` holds one box and gives both; ``bounds_array`` / ``flat_bounds`` accept any of the three forms (a
``Bounds``, 6 numbers or a (2, 3) array). Every box must be finite with max > min on each axis (ValueError naming
the bad value otherwise). Boxes are closed: points on a face are inside.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence, Union

import numpy as np

__all__ = ["Bounds", "BoundsLike", "bounds_array", "flat_bounds"]


@dataclasses.dataclass(frozen=True)
class Bounds:
    """An axis-aligned box. lo, hi: (x, y, z) minimum and maximum corners in metres, hi > lo on every axis."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self):
        lo = tuple(float(v) for v in self.lo)
        hi = tuple(float(v) for v in self.hi)
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"Bounds needs 3 numbers per corner, got lo={self.lo!r}, hi={self.hi!r}")
        if not all(np.isfinite(lo + hi)):
            raise ValueError(f"bounds must be finite, got lo={lo}, hi={hi}")
        for ax in range(3):
            if not hi[ax] > lo[ax]:
                raise ValueError(f"bounds max must exceed min on every axis; axis {ax} has [min, max] "
                                 f"[{lo[ax]}, {hi[ax]}]")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def of(cls, bounds: "BoundsLike") -> "Bounds":
        """A ``Bounds`` from a ``Bounds``, 6 numbers (x0, y0, z0, x1, y1, z1) or a (2, 3) [min; max] array."""
        if isinstance(bounds, Bounds):
            return bounds
        b = np.asarray(bounds, np.float64)
        if b.shape == (6,):
            b = b.reshape(2, 3)
        if b.shape != (2, 3):
            raise ValueError(f"bounds must be 6 numbers (x0, y0, z0, x1, y1, z1) or a (2, 3) [min; max] array, "
                             f"got shape {b.shape}")
        return cls(lo=tuple(b[0]), hi=tuple(b[1]))

    @property
    def flat(self) -> tuple[float, float, float, float, float, float]:
        """(x0, y0, z0, x1, y1, z1), metres: the form configs store."""
        return self.lo + self.hi  # type: ignore[return-value]

    def array(self, dtype=np.float32) -> np.ndarray:
        """(2, 3) array [min; max] (float32 by default)."""
        return np.asarray([self.lo, self.hi], dtype)

    @property
    def extent(self) -> np.ndarray:
        """(3,) float64 side lengths hi - lo, metres."""
        return np.asarray(self.hi) - np.asarray(self.lo)


BoundsLike = Union[Bounds, Sequence[float], np.ndarray]


def bounds_array(bounds: BoundsLike, dtype=np.float32) -> np.ndarray:
    """Any box form (``Bounds``, 6 numbers, (2, 3) array) -> the validated (2, 3) [min; max] array (float32)."""
    return Bounds.of(bounds).array(dtype)


def flat_bounds(bounds: BoundsLike) -> tuple[float, float, float, float, float, float]:
    """Any box form -> the validated 6 numbers (x0, y0, z0, x1, y1, z1) as Python floats."""
    return Bounds.of(bounds).flat
