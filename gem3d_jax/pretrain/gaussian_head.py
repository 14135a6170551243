"""GEM3D's Gaussian regressor (§3.1.3; docs/PAPER.md §1.7, §3.1): ResNetFC on trilinear F at the centres."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.geometry.bounds import bounds_array, flat_bounds
from gem3d_jax.nn.layers import pe_dim, positional_encoding
from gem3d_jax.nn.resnetfc import ResNetFC
from gem3d_jax.pretrain.config import GaussianConfig
from gem3d_jax.pretrain.reconstruction import logit
from gem3d_jax.splat.types import Gaussians

__all__ = ["GaussianHead"]


class GaussianHead(nnx.Module):
    """ResNetFC(PE(box-normalised centre), trilinear F(centre)) -> Gaussians (§3.1.3).

    Output groups and activations: colour 3 (sigmoid RGB), opacity 1 (sigmoid, bias ``opacity_bias``),
    rotation 4 (normalised quaternion wxyz, bias (1, 0, 0, 0) = identity), scale 3 (see ``scale_mode``), and, with
    ``with_offset``, a centre offset 3 (unbounded, ManiGaussian; small init).
    scale_mode: 'sigmoid' (GEM3D: min + (max - min) sigmoid) or 'exp_clamp' (ManiGaussian: exp(raw) clamped at
    ``scale_max``, bias log(scale_init)).
    Call: centres (B, N, 3) world, F (B, D, D, D, C), point_mask (B, N) bool or None (False -> opacity 0)
    -> (Gaussians with (B, N, ...) leaves, final centres (B, N, 3)).
    """

    def __init__(self, cfg: GaussianConfig, feat_dim: int, bounds: np.ndarray, *, with_offset: bool = False,
                 scale_mode: str = "sigmoid", rngs: nnx.Rngs):
        if scale_mode not in ("sigmoid", "exp_clamp"):
            raise ValueError(f"scale_mode must be 'sigmoid' or 'exp_clamp', got {scale_mode!r}")
        self.cfg, self.with_offset, self.scale_mode = cfg, with_offset, scale_mode
        self.bounds = flat_bounds(bounds_array(bounds))  # float32-rounded, as the geometry sees them
        n_out = 11 + (3 if with_offset else 0)
        if scale_mode == "sigmoid":
            s_bias = float(logit((cfg.scale_init - cfg.scale_min) / (cfg.scale_max - cfg.scale_min)))
        else:
            s_bias = float(np.log(cfg.scale_init))
        bias = np.zeros((n_out,), np.float32)
        bias[3] = cfg.opacity_bias
        bias[4] = 1.0  # quaternion w
        bias[8:11] = s_bias
        gain = np.full((n_out,), cfg.out_gain, np.float32)
        gain[0:3] = 5.0 * cfg.out_gain  # colour: start grey but let it move first
        if with_offset:
            gain[11:14] = 0.1 * cfg.out_gain
        base = nnx.initializers.lecun_normal()

        def kernel_init(key, shape, dtype=jnp.float32):
            return base(key, shape, dtype) * jnp.asarray(gain, dtype)

        self.net = ResNetFC(pe_dim(3, cfg.pe_freqs), feat_dim, cfg.hidden, n_out, n_blocks=cfg.n_blocks,
                            combine_layer=cfg.combine_layer, out_kernel_init=kernel_init,
                            out_bias_init=lambda *_: jnp.asarray(bias), rngs=rngs)

    def __call__(self, centres: jax.Array, F: jax.Array, point_mask: jax.Array | None = None):
        cfg = self.cfg
        bounds = bounds_array(self.bounds)
        u = (centres - bounds[0]) / (bounds[1] - bounds[0])
        z = jax.vmap(lambda vol, p: geo.trilinear_sample(vol, p, bounds))(F, centres)
        out = self.net(positional_encoding(u, cfg.pe_freqs, cfg.pe_factor), z)
        colors = jax.nn.sigmoid(out[..., 0:3])
        opac = jax.nn.sigmoid(out[..., 3])
        q = out[..., 4:8]
        quats = q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True) + 1e-12)
        if self.scale_mode == "sigmoid":
            scales = cfg.scale_min + (cfg.scale_max - cfg.scale_min) * jax.nn.sigmoid(out[..., 8:11])
        else:
            scales = jnp.minimum(jnp.exp(jnp.minimum(out[..., 8:11], 10.0)), cfg.scale_max)
        means = centres + out[..., 11:14] if self.with_offset else centres
        if point_mask is not None:
            opac = jnp.where(point_mask, opac, 0.0)
        return Gaussians(means=means, quats=quats, scales=scales, opacities=opac, colors=colors), means
