"""GEM3D's 3D feature extractor (Alg. 1; docs/PAPER.md §1.4): single-view RGB-D -> dense volumetric feature F.

The pretraining backbone, the policy's frozen teacher and the 'pretrain-finetune' encoder. Per scene: crop the
back-projected points to the bounds and farthest-point sample N of them, attach per-pixel 2D features, voxelise into
PerAct's 10-channel occupancy volume and a C-channel feature volume, fuse both with the 3D U-Net into F.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax import inputs
from gem3d_jax.errors import InputError
from gem3d_jax.nn.dinov2 import DinoV2ViTS14
from gem3d_jax.nn.encoders2d import DinoV2Encoder, SmallCNN
from gem3d_jax.nn.unet3d import UNet3D
from gem3d_jax.pretrain.config import Extractor3DConfig

__all__ = ["Extractor3D"]


class Extractor3D(nnx.Module):
    """The 3D feature extractor: the pretraining backbone, the policy's frozen teacher and the
    'pretrain-finetune' encoder.

    Call: rgb (B, H, W, 3) in [0, 1]; points (B, H, W, 3) world metres (back-projected, possibly SE(3)-augmented by
    the caller); valid (B, H, W) bool (depth hit). Returns F (B, D, D, D, feat_dim) and aux:
      'points' (B, N, 3) the FPS'd cropped cloud, 'point_mask' (B, N) bool, 'point_rgb' (B, N, 3),
      'num_points' (B,) int32 valid points inside the bounds before FPS, 'ok' (B,) bool (num_points >= min_points),
      'num_empty' () int32 count of not-ok scenes, 'occ' (B, D, D, D, 10) the occupancy volume,
      'bad_input' (B,) bool: a non-finite rgb pixel or a non-finite point marked valid (the flag inside jit).
    A not-ok scene (crop left fewer than ``min_points``) gets F = 0 exactly and no NaN anywhere. Called on concrete
    arrays (outside jit), bad input raises InputError naming the frame before anything runs (gem3d_jax/inputs.py).
    """

    def __init__(self, cfg: Extractor3DConfig, *, dino: DinoV2ViTS14 | None = None, rngs: nnx.Rngs):
        self.cfg = cfg
        enc = cfg.encoder2d
        if enc.kind == "cnn":
            self.encoder2d = SmallCNN(enc.out_dim, enc.cnn_width, groups=cfg.norm_groups, rngs=rngs)
        else:
            self.encoder2d = DinoV2Encoder(dino, image_size=enc.dino_image_size, freeze=enc.dino_freeze, rngs=rngs)
        in_ch = geo.OCCUPANCY_CHANNELS["occupancy"].stop + self.encoder2d.out_dim  # 10 + C2d (fusion input)
        self.unet = UNet3D(in_ch, cfg.unet_channels, cfg.feat_dim, upsample=cfg.unet_upsample,
                           groups=cfg.norm_groups, rngs=rngs)

    def sample_points(self, rgb, points, valid, feats=None):
        """Crop + FPS per scene. Returns (pts (B,N,3), mask (B,N), rgb (B,N,3), feats (B,N,C) or None, count (B,))."""
        cfg = self.cfg
        b = rgb.shape[0]
        bounds = cfg.bounds_array()
        pts = points.reshape(b, -1, 3)
        col = rgb.reshape(b, -1, 3)
        m = valid.reshape(b, -1).astype(bool) & geo.in_bounds(pts, bounds) & jnp.all(jnp.isfinite(pts), -1)
        count = jnp.sum(m.astype(jnp.int32), axis=1)
        n = cfg.fps_sample_num
        idx, smask = jax.vmap(lambda p, mm: geo.farthest_point_sample(jax.lax.stop_gradient(p), mm, n))(pts, m)
        take = jax.vmap(lambda x, i: x[i])
        sp = jnp.where(smask[..., None], take(pts, idx), 0.0)
        sc = take(col, idx)
        sf = None if feats is None else take(feats.reshape(b, -1, feats.shape[-1]), idx)
        return sp, smask, sc, sf, count

    def __call__(self, rgb: jax.Array, points: jax.Array, valid: jax.Array) -> tuple[jax.Array, dict]:
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or points.shape != rgb.shape or valid.shape != rgb.shape[:3]:
            raise InputError(f"Extractor3D expects rgb (B,H,W,3), points (B,H,W,3), valid (B,H,W); got "
                             f"{rgb.shape}, {points.shape}, {valid.shape}")
        if inputs.is_concrete(rgb, points, valid):
            inputs.check_unit_interval("rgb", rgb)
            inputs.check_finite("points", points, where=valid)
        bad_input = ~jnp.all(jnp.isfinite(rgb), axis=(1, 2, 3)) | jnp.any(
            valid.astype(bool) & ~jnp.all(jnp.isfinite(points), -1), axis=(1, 2))
        cfg = self.cfg
        bounds = cfg.bounds_array()
        feats2d = self.encoder2d(rgb)  # (B, H, W, C2d)
        sp, smask, sc, sf, count = self.sample_points(rgb, points, valid, feats2d)
        occ = jax.vmap(lambda p, c, mm: geo.occupancy_volume(p, c, mm, bounds, cfg.D))(sp, sc, smask)
        fvol = jax.vmap(lambda p, f, mm: geo.feature_volume(p, f, mm, bounds, cfg.D))(sp, sf, smask)
        F = self.unet(jnp.concatenate([occ, fvol.astype(occ.dtype)], axis=-1))
        ok = count >= cfg.min_points
        F = jnp.where(ok[:, None, None, None, None], F, 0.0)
        aux = dict(points=sp, point_mask=smask, point_rgb=sc, num_points=count, ok=ok,
                   num_empty=jnp.sum((~ok).astype(jnp.int32)), occ=occ, bad_input=bad_input)
        return F, aux
