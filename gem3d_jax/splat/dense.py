"""Dense reference renderer: every pixel against every Gaussian, plain autodiff. For tests only
(O(V H W N) memory and time); works in float64 under ``jax.experimental.enable_x64()``.

Same function as the tiled renderer: identical projection and culls, per-view depth sort of the centres,
alpha = min(0.99, o exp(-power)) with pairs skipped where power < 0 or alpha < 1/255, and compositing
stopped (exclusive) at the first Gaussian that would bring T to <= 1e-4. T comes from a cumulative sum of
log1p(-alpha) over the depth-sorted list, so the stop mask is a prefix of that list.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gem3d_jax.splat.projection import project
from gem3d_jax.splat.types import ALPHA_THRESHOLD, LOG_T_THRESHOLD, MAX_ALPHA, Gaussians, SplatOutput


def _dense_view(feats: jax.Array, valid: jax.Array, height: int, width: int):
    """feats (10, N), valid (N,) of one view -> C (H, W, 3), D (H, W), log T_final (H, W)."""
    dt = feats.dtype
    z = jnp.where(valid, feats[9], jnp.inf)
    order = jnp.argsort(z, stable=True)
    f = feats[:, order]
    jj, ii = jnp.meshgrid(jnp.arange(width, dtype=dt), jnp.arange(height, dtype=dt), indexing="xy")
    px = (jj + 0.5).reshape(-1)
    py = (ii + 0.5).reshape(-1)
    dx = f[0][None, :] - px[:, None]  # (P, N)
    dy = f[1][None, :] - py[:, None]
    power = 0.5 * (f[2][None] * dx * dx + f[4][None] * dy * dy) + f[3][None] * dx * dy
    alpha = jnp.minimum(MAX_ALPHA, f[5][None] * jnp.exp(-power))
    ok = (power >= 0) & (alpha >= ALPHA_THRESHOLD)
    alpha = jnp.where(ok, alpha, 0.0)
    l = jnp.log1p(-alpha)
    logT_incl = jnp.cumsum(l, axis=1)
    alive = logT_incl > LOG_T_THRESHOLD
    alive = jnp.cumsum((~alive).astype(jnp.int32), axis=1) == 0  # the stop is final: a prefix of the list
    w = jnp.where(alive, alpha * jnp.exp(logT_incl - l), 0.0)
    C = jnp.stack([jnp.sum(w * f[6 + k][None], axis=1) for k in range(3)], axis=-1)
    D = jnp.sum(w * f[9][None], axis=1)
    logT = jnp.sum(jnp.where(alive, l, 0.0), axis=1)
    return C.reshape(height, width, 3), D.reshape(height, width), logT.reshape(height, width)


def render_dense(
    gaussians: Gaussians,
    K: jax.Array,
    cam2world: jax.Array,
    height: int,
    width: int,
    background: jax.Array,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
) -> SplatOutput:
    """Dense reference for one scene: K (V, 3, 3), cam2world (V, 4, 4), background (3,). See ``render``."""
    proj = project(
        gaussians, K, cam2world, height, width, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
        radius_clip=radius_clip,
    )
    C, D, logT = jax.vmap(lambda f, v: _dense_view(f, v, height, width), in_axes=(1, 0))(proj.feats, proj.valid)
    T = jnp.exp(logT)
    rgb = C + T[..., None] * background.astype(C.dtype)
    V = K.shape[0]
    zeros = jnp.zeros((V,), jnp.int32)
    return SplatOutput(rgb=rgb, alpha=1.0 - T, depth=D, overflow=zeros, max_tile_count=zeros,
                       num_intersections=zeros)
