"""Differentiable 3D Gaussian splatting (3DGS / gsplat 'classic' maths) in JAX.

``render(gaussians, rig, height, width, background)`` -> ``SplatOutput(rgb, alpha, depth, overflow,
max_tile_count, num_intersections)``; ``count_intersections`` sizes the static buffers. Layers: ``projection``
(EWA), ``binning`` (tile lists), ``composite`` (the chunk maths), two raster kernels behind one custom VJP
(``raster``): the XLA one (``tiled``) and a Pallas-Triton GPU one (``pallas_gpu``), and a dense reference for tests
(``dense``). ``api`` validates, picks the backend (``resolve_backend``, ``probe_pallas``) and renders. The package
depends on ``gem3d_jax.geometry`` only (``Rig``, quaternions).
"""

from gem3d_jax.splat.api import BACKENDS, count_intersections, probe_pallas, render, resolve_backend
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
    "probe_pallas",
    "project",
    "render",
    "render_dense",
    "resolve_backend",
]
