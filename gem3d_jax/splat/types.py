"""Data types and constants of the Gaussian-splatting renderer.

Constants follow gsplat 1.5 (Common.h / _constants.py) and the INRIA 3DGS rasteriser, which agree:
alpha is clamped to 0.99, pairs with alpha < 1/255 are skipped and compositing stops before the
transmittance would reach 1e-4 (= (1 - 0.99)^2, which keeps 1 / (1 - alpha) bounded in the backward).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

ALPHA_THRESHOLD = 1.0 / 255.0  # pairs with alpha below this are skipped (gsplat ALPHA_THRESHOLD)
MAX_ALPHA = 0.99  # alpha = min(MAX_ALPHA, o * exp(-power)) (gsplat MAX_ALPHA)
TRANSMITTANCE_THRESHOLD = 1e-4  # stop before T would fall to <= this (gsplat TRANSMITTANCE_THRESHOLD)
LOG_T_THRESHOLD = math.log(TRANSMITTANCE_THRESHOLD)  # the same test in log space: log T <= this stops
GAUSSIAN_EXTEND = 3.33  # cap of the opacity-aware extent k (gsplat GAUSSIAN_EXTEND)
SH_C0 = 0.28209479177387814  # degree-0 real spherical-harmonic constant
SH_C1 = 0.4886025119029199  # degree-1 real spherical-harmonic constant

# Rows of the per-intersection feature table (F, L) that the rasterisers read (structure of arrays).
FEATURES = ("mean_x", "mean_y", "conic_a", "conic_b", "conic_c", "opacity", "red", "green", "blue", "depth")
NUM_FEATURES = len(FEATURES)


@struct.dataclass
class Gaussians:
    """N 3D Gaussians of one scene (add leading axes for a batch of scenes and ``jax.vmap`` or pass them to
    ``render`` directly).

    means: (N, 3) float32 world metres.
    quats: (N, 4) float32 rotation quaternions (w, x, y, z); normalised inside the renderer (unit norm expected).
    scales: (N, 3) float32 positive standard deviations along the rotated axes, metres.
    opacities: (N,) float32 in (0, 1); below 1/255 a Gaussian is culled (as in gsplat).
    colors: either (N, 3) float32 plain RGB (used as given, no clamp), or (N, K, 3) real spherical-harmonic
        coefficients with K = 1 (degree 0) or K = 4 (degree 1) in gsplat's order; then the colour seen from a
        camera is max(0, SH(dir) + 0.5) with dir the unit vector from the camera centre to the mean
        (the INRIA / gsplat convention).
    """

    means: jax.Array
    quats: jax.Array
    scales: jax.Array
    opacities: jax.Array
    colors: jax.Array

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[-2]


@struct.dataclass
class SplatOutput:
    """What ``render`` returns for V views (leading batch axes follow those of the inputs).

    rgb: (V, H, W, 3) float32, sum_i w_i c_i + T_final * background, w_i = alpha_i T_i.
    alpha: (V, H, W) float32, accumulated opacity 1 - T_final.
    depth: (V, H, W) float32 metres, alpha-composited camera z of the Gaussian centres, sum_i w_i z_i
        (no background term; divide by ``alpha`` for the expected depth of the visible surface).
    overflow: (V,) int32, tile-Gaussian intersections dropped in each view because a tile list exceeded
        ``tile_capacity`` or the intersection buffer ``max_intersections`` was full; 0 means exact. Dropped
        intersections are always the farthest (in depth order) of their tile. The dense backend returns 0.
    max_tile_count: (V,) int32, the longest tile list of each view before truncation (use it to size
        ``tile_capacity``; it only counts intersections that fitted in the intersection buffer).
    num_intersections: (V,) int32, tile-Gaussian intersections of each view before any drop (size
        ``max_intersections`` from their sum over the views of a scene). The dense backend returns 0.
    """

    rgb: jax.Array
    alpha: jax.Array
    depth: jax.Array
    overflow: jax.Array
    max_tile_count: jax.Array
    num_intersections: jax.Array


def as_gaussians(means, quats, scales, opacities, colors) -> Gaussians:
    """Builds ``Gaussians`` from array-likes (float32)."""
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Gaussians(f(means), f(quats), f(scales), f(opacities), f(colors))


def check_bwd_groups(groups, tile_size: int) -> None:
    """ValueError unless ``groups`` (RasterConfig.bwd_groups) is a power of two dividing the tile's pixels."""
    P = tile_size * tile_size
    if not isinstance(groups, int) or isinstance(groups, bool) or groups < 1 or groups & (groups - 1) or P % groups:
        raise ValueError(f"bwd_groups must be a power of two dividing the tile's {P} pixels, got {groups!r}")


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """Static configuration of one rasteriser call (hashable; a ``custom_vjp`` non-differentiable argument),
    shared by the XLA (``tiled``) and Pallas (``pallas_gpu``) kernels."""

    tiles_x: int
    tiles_y: int
    tile_size: int
    capacity: int  # per-tile list capacity (lists are already truncated to it)
    chunk: int  # list entries per compositing step (power of two for the Pallas kernel)
    backend: str  # "xla" or "pallas"
    interpret: bool = False  # run the Pallas kernel in interpret mode (CPU tests)
    num_warps: int = 8
    unroll: int = 4  # Pallas kernel: chunks per "every pixel stopped?" test
    # Pallas backward: pixel groups per tile whose partial gradient sums are written per intersection (1: one sum
    # over the tile's pixels, a cross-warp reduction per gradient field and chunk; num_warps: one group per warp,
    # reductions inside a warp, and a group-sum in XLA afterwards). An experiment of the kernel-v2 work
    # (benchmarks/profile_splat.py --bwd-groups); the XLA path ignores it.
    bwd_groups: int = 1

    def __post_init__(self):
        check_bwd_groups(self.bwd_groups, self.tile_size)

    @property
    def tiles_per_view(self) -> int:
        return self.tiles_x * self.tiles_y
