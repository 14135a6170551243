"""Differentiable 3D Gaussian splatting (3DGS / gsplat 'classic' maths) in JAX.

``render(gaussians, rig, height, width, background)`` -> ``SplatOutput(rgb, alpha, depth, overflow,
max_tile_count, num_intersections)``; ``count_intersections`` sizes the static buffers. Paths: a tile-binned
XLA rasteriser with a recompute-based custom VJP (``tiled``), the same rasteriser as a Pallas-Triton GPU kernel
(``pallas_gpu``), and a dense reference for tests (``dense``).
"""

from gem3d_jax.splat.api import BACKENDS, count_intersections, render, resolve_backend
from gem3d_jax.splat.dense import render_dense
from gem3d_jax.splat.projection import Projected, project
from gem3d_jax.splat.types import Gaussians, SplatOutput, as_gaussians

__all__ = [
    "BACKENDS",
    "Gaussians",
    "Projected",
    "SplatOutput",
    "as_gaussians",
    "count_intersections",
    "project",
    "render",
    "render_dense",
    "resolve_backend",
]
