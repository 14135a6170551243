"""ManiGaussian, trained jointly with the policy (method ``manigaussian_joint``; issue 18; docs/PAPER.md §3).

The official code (github.com/GuanxingLu/ManiGaussian, ``agents/manigaussian_bc/``) regresses one Gaussian per
front-view pixel from the policy's d0 volume, renders it into a surround view with a differentiable rasteriser and
trains the whole policy with ``L = L_BC + lambda_nerf (L_rgb + lambda_dyna L_dyna)``. Here:

  front-view points p (B, N = H W, 3) world, d0 (B, D, D, D, C_v) the policy's voxel volume
  canonical u = (p - lo) / (hi - lo); latent z = trilinear d0(p); x = PE(u) (6 octaves, factor 1.5 -> 39)
  ResNetFC(x, z) (512 wide, 5 blocks, z added into the first 3) -> softplus_beta=100 -> Linear(23, 23) -> raw
  raw = [offset 3 | opacity 1 | scale 3 | rotation 4 | SH DC 3 | SH rest 9]          (official order; no semantics)
  centre = p + offset (unbounded); opacity = sigmoid; scale = min(exp(raw), 0.05); quaternion normalised;
  colour = degree-1 SH (N, 4, 3)                                                     -> gem3d_jax.splat.render
  L_rgb = MSE(render into one random surround view of o_t, its image)               (black background)
  dynamics: DeformField = ResNetFC([detached Gaussian params 23 | PE(u) 39 | action 8], z) -> (d_xyz 3, d_rot 4);
  the next keyframe's Gaussians are (centre + d_xyz, normalise(rot + d_rot), the rest copied, detached), rendered
  into an independently drawn surround view of the next keyframe o_{t+1}: L_dyna = MSE; on from
  ``mg_dyna_warmup_frac`` of training (the official 3000 of 100,010 steps = 3%).

Variant: geometry + dynamics ('w_geo_dyna'). The official full model adds a semantic branch distilled from Stable
Diffusion features; we have no such 2D feature source in the policy's data, so it is left out (the paper does not say
which variant GEM3D compared against).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.geometry.camera import Rig
from gem3d_jax.metrics import mean_psnr
from gem3d_jax.nn.layers import pe_dim, positional_encoding
from gem3d_jax.nn.resnetfc import ResNetFC
from gem3d_jax.splat import Gaussians, render

__all__ = ["NUM_RAW", "ACTION_DIM", "GaussianRegressor", "DeformField", "ManiGaussianAux", "pick_view",
           "view_mse"]

# raw output groups (official GSPointCloudRegresser order without the 3 semantic channels)
SLICES = dict(offset=(0, 3), opacity=(3, 4), scale=(4, 7), rot=(7, 11), sh_dc=(11, 14), sh_rest=(14, 23))
NUM_RAW = 23
ACTION_DIM = 8  # next keyframe position 3 + quaternion wxyz 4 + gripper open 1 (official: GT next pose + open)
DYNA_IN = NUM_RAW  # the detached Gaussian parameters the deformation field reads (xyz, SH, rot, scale, opacity)


def _softplus_beta(x: jax.Array, beta: float = 100.0) -> jax.Array:
    """torch.nn.Softplus(beta): log(1 + exp(beta x)) / beta."""
    return jax.nn.softplus(beta * x) / beta


def _normalise(q: jax.Array) -> jax.Array:
    return q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True) + 1e-12)


class GaussianRegressor(nnx.Module):
    """d0 + points -> Gaussians (ManiGaussian's ResnetFC + GSPointCloudRegresser).

    Call: points (B, N, 3) world metres, d0 (B, D, D, D, C) over ``bounds``, mask (B, N) bool (False -> opacity 0)
    -> (Gaussians with (B, N, ...) leaves (colours (B, N, 4, 3) SH degree 1), params (B, N, 23) detached-ready
    [means 3, SH DC 3, SH rest 9, rot 4, scale 3, opacity 1], latent z (B, N, C)).
    """

    def __init__(self, latent_dim: int, bounds, *, hidden: int = 512, n_blocks: int = 5, combine_layer: int = 3,
                 pe_freqs: int = 6, pe_factor: float = 1.5, scale_max: float = 0.05, rngs: nnx.Rngs):
        self.bounds = geo.flat_bounds(bounds)
        self.pe_freqs, self.pe_factor, self.scale_max = int(pe_freqs), float(pe_factor), float(scale_max)
        self.net = ResNetFC(pe_dim(3, pe_freqs), latent_dim, hidden, NUM_RAW, n_blocks=n_blocks,
                            combine_layer=combine_layer, rngs=rngs)
        # official: Linear(26, 26) after softplus(beta=100); its splatter-image bias inits are computed but never
        # applied, so none are here either (initial scales sit at the 0.05 m clamp, opacities near 0.5)
        self.out = nnx.Linear(NUM_RAW, NUM_RAW, rngs=rngs)

    def encode(self, points: jax.Array, d0: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(PE of the canonical coordinates (B, N, 39), trilinear latent (B, N, C))."""
        bnd = geo.bounds_array(self.bounds)
        u = (points - bnd[0]) / (bnd[1] - bnd[0])
        # official: grid_sample(align_corners=True) on [-1, 1]; ours: the repository's voxel-centre convention
        # (align_corners=False, docs/CONTRACTS.md §1), zero outside the box
        z = jax.vmap(lambda v, p: geo.trilinear_sample(v, p, bnd))(d0.astype(jnp.float32), points)
        return positional_encoding(u, self.pe_freqs, self.pe_factor), z

    def __call__(self, points: jax.Array, d0: jax.Array, mask: jax.Array | None = None):
        x, z = self.encode(points, d0)
        raw = self.out(_softplus_beta(self.net(x, z)))
        g = lambda k: raw[..., SLICES[k][0]:SLICES[k][1]]  # noqa: E731
        means = points + g("offset")
        opac = jax.nn.sigmoid(g("opacity")[..., 0])
        if mask is not None:
            opac = jnp.where(mask, opac, 0.0)
        # exp then clamp_max(0.05) as the official code (no gradient above the clamp); the min() inside the exp only
        # keeps it finite and does not change any value below the clamp
        scales = jnp.minimum(jnp.exp(jnp.minimum(g("scale"), 10.0)), self.scale_max)
        quats = _normalise(g("rot"))
        sh = jnp.concatenate([g("sh_dc")[..., None, :], g("sh_rest").reshape(raw.shape[:-1] + (3, 3))], -2)
        gauss = Gaussians(means=means, quats=quats, scales=scales, opacities=opac, colors=sh)
        params = jnp.concatenate([means, g("sh_dc"), g("sh_rest"), quats, scales, opac[..., None]], -1)
        return gauss, params, (x, z)


class DeformField(nnx.Module):
    """ManiGaussian's ``gs_deformation_field``: ResNetFC([params 23 | PE 39 | action 8], latent) -> (d_xyz, d_rot).

    Call: params (B, N, 23) (detached inside), pe (B, N, 39), z (B, N, C), action (B, 8) -> (B, N, 3), (B, N, 4).
    """

    def __init__(self, latent_dim: int, pe_width: int, *, hidden: int = 512, n_blocks: int = 5, combine_layer: int = 3,
                 rngs: nnx.Rngs):
        # Output layer zero-initialised (ours; the official uses PyTorch's default init): the deformation starts as
        # the identity, so the first dynamics renders are the current Gaussians instead of a random scatter of them
        self.net = ResNetFC(DYNA_IN + pe_width + ACTION_DIM, latent_dim, hidden, 7, n_blocks=n_blocks,
                            combine_layer=combine_layer, out_kernel_init=nnx.initializers.zeros_init(), rngs=rngs)

    def __call__(self, params: jax.Array, pe: jax.Array, z: jax.Array, action: jax.Array):
        a = jnp.broadcast_to(action[:, None, :], params.shape[:2] + (ACTION_DIM,))
        out = self.net(jnp.concatenate([jax.lax.stop_gradient(params), pe, a], -1), z)
        return out[..., :3], out[..., 3:7]


def pick_view(key: jax.Array, batch_size: int, num_views: int) -> jax.Array:
    """(B,) int32 uniform view indices (one random target view per sample and step, as the official code)."""
    return jax.random.randint(key, (batch_size,), 0, num_views)


def _take(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x (B, V, ...) at idx (B,) -> (B, 1, ...)."""
    return jax.vmap(lambda a, i: a[i][None])(x, idx)


def view_mse(pred: jax.Array, target: jax.Array) -> jax.Array:
    """Official ``l2_loss``: the mean of the squared error over every pixel and channel. (B, 1, H, W, 3) -> ()."""
    return jnp.mean((pred.astype(jnp.float32) - target.astype(jnp.float32)) ** 2)


class ManiGaussianAux(nnx.Module):
    """The joint ManiGaussian branch of a policy (built by ``PolicyModel`` when ``cfg.aux == 'manigaussian'``).

    ``loss(d0, batch, aug_T, key, step)``: d0 (B, D, D, D, C_v); batch with (augmented) points (B, H, W, 3), valid
    (B, H, W), action_pos (B, 3), action_quat (B, 4), action_grip (B,), sup_rgb / next_sup_rgb (B, V, Hs, Ws, 3) in
    [0, 1], sup_K (B, V, 3, 3), sup_cam2world (B, V, 4, 4); aug_T (B, 4, 4) the SE(3) augmentation of the step (the
    cameras move with the scene) -> dict(aux (), aux_rgb (), aux_dyna (), aux_dyna_on (), aux_psnr ()).
    """

    def __init__(self, cfg, *, rngs: nnx.Rngs):
        self.cfg = cfg
        kw = dict(hidden=cfg.aux_hidden, n_blocks=cfg.aux_blocks, combine_layer=cfg.aux_combine_layer)
        self.regressor = GaussianRegressor(cfg.voxel_dim, cfg.bounds_array, pe_freqs=cfg.aux_pe_freqs,
                                           pe_factor=cfg.aux_pe_factor, scale_max=cfg.mg_scale_max, rngs=rngs, **kw)
        self.deform = DeformField(cfg.voxel_dim, pe_dim(3, cfg.aux_pe_freqs), rngs=rngs, **kw)

    def gaussians(self, d0: jax.Array, points: jax.Array, valid: jax.Array):
        """d0 (B, D, D, D, C), points (B, H, W, 3), valid (B, H, W) -> (Gaussians (B, N, ...), params, (pe, z))."""
        b = points.shape[0]
        pts = points.reshape(b, -1, 3).astype(jnp.float32)
        mask = valid.reshape(b, -1).astype(bool) & geo.in_bounds(pts, self.cfg.bounds_array)
        return self.regressor(pts, d0, mask)

    def _render(self, gauss: Gaussians, K: jax.Array, c2w: jax.Array, hs: int, ws: int) -> jax.Array:
        out = render(gauss, Rig(K=K, cam2world=c2w), hs, ws, jnp.zeros((3,), jnp.float32),
                     backend=self.cfg.aux_splat_backend, tile_capacity=self.cfg.aux_tile_capacity)
        return out.rgb

    def loss(self, d0: jax.Array, batch: Mapping[str, jax.Array], aug_T: jax.Array, key: jax.Array,
             step: jax.Array) -> dict:
        cfg = self.cfg
        b, V, hs, ws, _ = batch["sup_rgb"].shape
        c2w = jnp.einsum("bij,bvjk->bvik", aug_T, batch["sup_cam2world"].astype(jnp.float32))
        K = batch["sup_K"].astype(jnp.float32)
        k_cur, k_next = jax.random.split(key)
        gauss, params, (pe, z) = self.gaussians(d0, batch["points"], batch["valid"])
        v = pick_view(k_cur, b, V)
        pred = self._render(gauss, _take(K, v), _take(c2w, v), hs, ws)
        tgt = _take(batch["sup_rgb"], v).astype(jnp.float32)
        l_rgb = view_mse(pred, tgt)
        # dynamics: deform the current Gaussians by the action to the next keyframe, render into o_{t+1}'s view
        action = jnp.concatenate([batch["action_pos"].astype(jnp.float32), batch["action_quat"].astype(jnp.float32),
                                  jnp.asarray(batch["action_grip"], jnp.float32)[:, None]], -1)
        d_xyz, d_rot = self.deform(params, pe, z, action)
        sg = jax.lax.stop_gradient
        nxt = Gaussians(means=sg(gauss.means) + d_xyz, quats=_normalise(sg(gauss.quats) + d_rot),
                        scales=sg(gauss.scales), opacities=sg(gauss.opacities), colors=sg(gauss.colors))
        vn = pick_view(k_next, b, V)
        pred_n = self._render(nxt, _take(K, vn), _take(c2w, vn), hs, ws)
        l_dyna = view_mse(pred_n, _take(batch["next_sup_rgb"], vn))
        warm = int(round(cfg.mg_dyna_warmup_frac * cfg.total_steps))
        on = (jnp.asarray(step) >= warm).astype(jnp.float32)
        total = l_rgb + on * cfg.mg_dyna_weight * l_dyna
        psnr = mean_psnr(sg(pred).reshape((-1, hs, ws, 3)), tgt.reshape((-1, hs, ws, 3)))
        return dict(aux=total, aux_rgb=l_rgb, aux_dyna=l_dyna, aux_dyna_on=on, aux_psnr=psnr)
