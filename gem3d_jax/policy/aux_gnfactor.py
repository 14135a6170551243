"""GNFactor, trained jointly with the policy (method ``gnfactor``; issue 18; docs/PAPER.md §4).

The official code (github.com/YanjieZe/GNFactor, ``agents/gnfactor_bc/neural_rendering.py``, a pixelNeRF-style
renderer) conditions a NeRF MLP on the policy's d0 volume and trains the whole policy with
``L = L_BC + lambda_nerf L_nerf``, lambda_nerf = 0.01. Here, per sample and step:

  one random surround view of o_t; ``nerf_rays`` random pixels of it -> rays (origin o, unit direction d)
  coarse: ``nerf_coarse`` stratified distances t in [near, far]; x = o + t d
  field: ResNetFC([PE(u) 39 | d 3], z = trilinear d0(x)) -> rgb = sigmoid, sigma = softplus   (u box-normalised x)
  quadrature (NeRF): delta_i = t_{i+1} - t_i (the last: far - t_S), alpha_i = 1 - exp(-sigma_i delta_i),
    T_i = exp(-sum_{j<i} sigma_j delta_j), w_i = T_i alpha_i, C = sum w_i c_i (black background), depth = sum w_i t_i
  fine: ``nerf_fine - nerf_fine_depth`` samples drawn in the coarse bins by the coarse weights and
    ``nerf_fine_depth`` around the coarse depth (std 1 cm, pixelNeRF's), merged with the coarse ones and sorted
  L_nerf = MSE(C_coarse, rgb) + MSE(C_fine, rgb)

The official MLP also outputs a 512-d feature supervised by Stable Diffusion features (weight 0.01); the policy's
demonstrations have no 2D feature source, so that term is left out. Sizes: official 512 rays, 64 + 32 samples, a
512-wide 5-block MLP (~0.8 TFLOP a step at batch 1); the tiny / small presets use fewer rays, samples and width
(experiments/configs.py).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.metrics import mean_psnr
from gem3d_jax.nn.layers import pe_dim, positional_encoding
from gem3d_jax.nn.resnetfc import ResNetFC
from gem3d_jax.policy.aux_manigaussian import pick_view

__all__ = ["DEPTH_STD", "volume_render", "pixel_rays", "stratified_samples", "fine_samples", "NeRFField",
           "GNFactorAux"]

DEPTH_STD = 0.01  # metres: spread of the depth-guided fine samples (pixelNeRF's depth_std)


def volume_render(sigma: jax.Array, rgb: jax.Array, t: jax.Array, far: float) -> dict:
    """NeRF quadrature along rays. sigma (R, S) >= 0 per metre, rgb (R, S, 3), t (R, S) sorted distances (metres),
    far: the end of the last interval. Returns dict(rgb (R, 3) black background, depth (R,) sum w t, acc (R,),
    weights (R, S))."""
    delta = jnp.concatenate([t[:, 1:] - t[:, :-1], far - t[:, -1:]], -1)
    tau = sigma * jnp.maximum(delta, 0.0)
    alpha = 1.0 - jnp.exp(-tau)
    T = jnp.exp(-(jnp.cumsum(tau, -1) - tau))  # exclusive: the transmittance before sample i
    w = T * alpha
    return dict(rgb=jnp.sum(w[..., None] * rgb, -2), depth=jnp.sum(w * t, -1), acc=jnp.sum(w, -1), weights=w)


def pixel_rays(K: jax.Array, cam2world: jax.Array, pix: jax.Array, width: int) -> tuple[jax.Array, jax.Array]:
    """Rays through flat pixel indices pix (R,) of one camera K (3, 3), cam2world (4, 4) -> origins (R, 3), unit
    directions (R, 3), world. Pixel (i, j) = pix // W, pix % W is the image point (j + 0.5, i + 0.5)."""
    i = (pix // width).astype(jnp.float32)
    j = (pix % width).astype(jnp.float32)
    x = (j + 0.5 - K[0, 2]) / K[0, 0]
    y = (i + 0.5 - K[1, 2]) / K[1, 1]
    d_cam = jnp.stack([x, y, jnp.ones_like(x)], -1)
    d = d_cam @ cam2world[:3, :3].T
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    return jnp.broadcast_to(cam2world[:3, 3], d.shape), d


def stratified_samples(key: jax.Array, num_rays: int, n: int, near: float, far: float) -> jax.Array:
    """(R, n) distances: one uniform draw in each of n equal bins of [near, far] (sorted)."""
    u = jax.random.uniform(key, (num_rays, n))
    return near + (far - near) * (jnp.arange(n, dtype=jnp.float32) + u) / n


def fine_samples(key: jax.Array, weights: jax.Array, depth: jax.Array, n_importance: int, n_depth: int,
                 near: float, far: float) -> jax.Array:
    """Fine distances (R, n_importance + n_depth): n_importance drawn uniformly inside coarse bins picked with
    probability ~ weights + 1e-5 (the coarse bins are the equal parts of [near, far]); n_depth ~ N(depth, DEPTH_STD)
    clipped to [near, far]. Not differentiated (stop_gradient)."""
    R, n_c = weights.shape
    k1, k2, k3 = jax.random.split(key, 3)
    parts = []
    if n_importance:
        w = jax.lax.stop_gradient(weights) + 1e-5
        cdf = jnp.cumsum(w / jnp.sum(w, -1, keepdims=True), -1)
        u = jax.random.uniform(k1, (R, n_importance))
        bins = jax.vmap(lambda c, x: jnp.searchsorted(c, x, side="right"))(cdf, u)
        bins = jnp.minimum(bins, n_c - 1).astype(jnp.float32)
        parts.append(near + (far - near) * (bins + jax.random.uniform(k2, (R, n_importance))) / n_c)
    if n_depth:
        d = jax.lax.stop_gradient(depth)[:, None] + DEPTH_STD * jax.random.normal(k3, (R, n_depth))
        parts.append(jnp.clip(d, near, far))
    return jnp.concatenate(parts, -1)


class NeRFField(nnx.Module):
    """GNFactor's field: ResNetFC([PE(u) | view direction], trilinear d0) -> (sigma = softplus, rgb = sigmoid).

    Call: x (B, R, S, 3) world, d (B, R, 3) unit directions, d0 (B, D, D, D, C) -> sigma (B, R, S), rgb (B, R, S, 3).
    """

    def __init__(self, latent_dim: int, bounds, *, hidden: int = 512, n_blocks: int = 5, combine_layer: int = 3,
                 pe_freqs: int = 6, pe_factor: float = 1.5, rngs: nnx.Rngs):
        self.bounds = geo.flat_bounds(bounds)
        self.pe_freqs, self.pe_factor = int(pe_freqs), float(pe_factor)
        # official use_viewdirs True: the raw unit direction (not encoded) is appended to PE(xyz)
        self.net = ResNetFC(pe_dim(3, pe_freqs) + 3, latent_dim, hidden, 4, n_blocks=n_blocks,
                            combine_layer=combine_layer, rngs=rngs)

    def __call__(self, x: jax.Array, d: jax.Array, d0: jax.Array):
        bnd = geo.bounds_array(self.bounds)
        b = x.shape[0]
        z = jax.vmap(lambda v, p: geo.trilinear_sample(v, p, bnd))(d0.astype(jnp.float32), x.reshape(b, -1, 3))
        z = z.reshape(x.shape[:-1] + (z.shape[-1],))
        u = (x - bnd[0]) / (bnd[1] - bnd[0])
        dirs = jnp.broadcast_to(d[:, :, None, :], x.shape)
        out = self.net(jnp.concatenate([positional_encoding(u, self.pe_freqs, self.pe_factor), dirs], -1), z)
        return jax.nn.softplus(out[..., 3]), jax.nn.sigmoid(out[..., :3])


class GNFactorAux(nnx.Module):
    """The joint GNFactor branch of a policy (built by ``PolicyModel`` when ``cfg.aux == 'gnfactor'``).

    ``loss(d0, batch, aug_T, key, step)``: d0 (B, D, D, D, C_v); batch with sup_rgb (B, V, Hs, Ws, 3) in [0, 1],
    sup_K (B, V, 3, 3), sup_cam2world (B, V, 4, 4); aug_T (B, 4, 4) the step's SE(3) augmentation (cameras move
    with the scene) -> dict(aux (), aux_rgb (), aux_rgb_coarse (), aux_rgb_fine (), aux_psnr ()).
    """

    def __init__(self, cfg, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.field = NeRFField(cfg.voxel_dim, cfg.bounds_array, hidden=cfg.aux_hidden, n_blocks=cfg.aux_blocks,
                               combine_layer=cfg.aux_combine_layer, pe_freqs=cfg.aux_pe_freqs,
                               pe_factor=cfg.aux_pe_factor, rngs=rngs)

    def render_rays(self, d0: jax.Array, origins: jax.Array, dirs: jax.Array, key: jax.Array) -> dict:
        """origins, dirs (B, R, 3) -> dict(coarse (B, R, 3), fine (B, R, 3) or None, depth (B, R))."""
        cfg = self.cfg
        b, R = origins.shape[:2]
        kc, kf = jax.random.split(key)
        near, far = cfg.nerf_near, cfg.nerf_far
        t_c = stratified_samples(kc, b * R, cfg.nerf_coarse, near, far).reshape(b, R, -1)

        def shade(t):
            x = origins[:, :, None, :] + t[..., None] * dirs[:, :, None, :]
            sigma, rgb = self.field(x, dirs, d0)
            r = jax.vmap(lambda s, c, tt: volume_render(s, c, tt, far))(sigma, rgb, t)
            return r

        rc = shade(t_c)
        out = dict(coarse=rc["rgb"], fine=None, depth=rc["depth"])
        if cfg.nerf_fine > 0:
            t_f = fine_samples(kf, rc["weights"].reshape(b * R, -1), rc["depth"].reshape(-1),
                               cfg.nerf_fine - cfg.nerf_fine_depth, cfg.nerf_fine_depth, near, far).reshape(b, R, -1)
            t_all = jnp.sort(jnp.concatenate([t_c, t_f], -1), -1)
            rf = shade(jax.lax.stop_gradient(t_all))
            out.update(fine=rf["rgb"], depth=rf["depth"])
        return out

    def loss(self, d0: jax.Array, batch: Mapping[str, jax.Array], aug_T: jax.Array, key: jax.Array,
             step: jax.Array) -> dict:
        cfg = self.cfg
        b, V, hs, ws, _ = batch["sup_rgb"].shape
        kv, kp, kr = jax.random.split(key, 3)
        v = pick_view(kv, b, V)
        K = jax.vmap(lambda a, i: a[i])(batch["sup_K"].astype(jnp.float32), v)
        c2w = jnp.einsum("bij,bjk->bik", aug_T, jax.vmap(lambda a, i: a[i])(batch["sup_cam2world"], v)
                         .astype(jnp.float32))
        # rays drawn with replacement (ours; the official samples pixels without replacement)
        pix = jax.random.randint(kp, (b, cfg.nerf_rays), 0, hs * ws)
        origins, dirs = jax.vmap(lambda k, c, p: pixel_rays(k, c, p, ws))(K, c2w, pix)
        img = jax.vmap(lambda a, i: a[i])(batch["sup_rgb"], v).reshape(b, hs * ws, 3)
        tgt = jnp.take_along_axis(img, pix[..., None], 1).astype(jnp.float32)  # (B, R, 3)
        r = self.render_rays(d0, origins, dirs, kr)
        l_c = jnp.mean((r["coarse"] - tgt) ** 2)
        l_f = jnp.mean((r["fine"] - tgt) ** 2) if r["fine"] is not None else jnp.zeros((), jnp.float32)
        best = l_f if r["fine"] is not None else l_c
        pred = jax.lax.stop_gradient(r["fine"] if r["fine"] is not None else r["coarse"])
        psnr = mean_psnr(pred[:, None], tgt[:, None])  # the rays of a sample as one (1, R, 3) image
        return dict(aux=l_c + l_f, aux_rgb=best, aux_rgb_coarse=l_c, aux_rgb_fine=l_f, aux_psnr=psnr)
