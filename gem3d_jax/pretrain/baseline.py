"""ManiGaussian-style reconstruction baseline for the paper's Table 5 (docs/PAPER.md §3).

Same ``Extractor3D`` (U-Net volume F) as GEM3D; one Gaussian per point of the input view's cropped, FPS'd cloud
(the extractor's ``aux['points']``, N = fps_sample_num), centre = point + a predicted, unbounded offset;
ResNetFC(PE(box-normalised xyz), trilinear F) -> offset, colour (sigmoid RGB), opacity (sigmoid, bias -2),
scale (exp, clamped at 0.05 m, bias log 0.02: ManiGaussian's), rotation (normalised quaternion). Trained with
plain MSE on one random supervision view per scene per step (ManiGaussian's recipe). No Chamfer stages and no
semantic / dynamics branches (ManiGaussian's 'w_geo' variant; which variant the paper compared is not given).
Its Gaussian centres are exposed (``points``) so that Chamfer can be evaluated against the GT.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.metrics import mean_psnr, ssim
from gem3d_jax.nn.dinov2 import DinoV2ViTS14
from gem3d_jax.pretrain.losses import mse, render_views
from gem3d_jax.pretrain.config import BaselineConfig, Extractor3DConfig, GaussianConfig, GEM3DConfig  # noqa: F401
from gem3d_jax.pretrain.extractor import Extractor3D
from gem3d_jax.pretrain.gaussian_head import GaussianHead

__all__ = ["BaselineConfig", "ManiGaussianBaseline", "baseline_loss", "pick_one_view"]


class ManiGaussianBaseline(nnx.Module):
    """Call: rgb (B, H, W, 3), points (B, H, W, 3), valid (B, H, W) -> dict('F', 'gaussians' (B, N, ...) leaves,
    'points' (B, N, 3) Gaussian centres, 'point_mask' (B, N) bool, 'aux')."""

    def __init__(self, cfg: BaselineConfig, *, dino: DinoV2ViTS14 | None = None, rngs: nnx.Rngs):
        self.cfg = cfg
        self.extractor = Extractor3D(cfg.extractor, dino=dino, rngs=rngs)
        self.gaussian_head = GaussianHead(cfg.gaussians, cfg.extractor.feat_dim, cfg.bounds_array(),
                                          with_offset=True, scale_mode="exp_clamp", rngs=rngs)

    def __call__(self, rgb: jax.Array, points: jax.Array, valid: jax.Array) -> dict:
        F, aux = self.extractor(rgb, points, valid)
        mask = aux["point_mask"] & aux["ok"][:, None]
        gauss, centres = self.gaussian_head(aux["points"], F, mask)
        return dict(F=F, gaussians=gauss, points=centres, point_mask=mask, aux=aux)


def pick_one_view(sup_mask: jax.Array, key: jax.Array) -> jax.Array:
    """(B, V) bool -> (B,) int32: one uniformly random available view per scene (view 0 if none)."""
    logits = jnp.where(sup_mask.astype(bool), 0.0, -jnp.inf)
    logits = jnp.where(jnp.any(sup_mask, -1, keepdims=True), logits, 0.0)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def baseline_loss(model: ManiGaussianBaseline, batch: Mapping[str, jax.Array], *, render_fn, cfg: BaselineConfig,
                  use_render: bool = True, key: jax.Array | None = None, view_index: jax.Array | None = None
                  ) -> tuple[jax.Array, dict]:
    """MSE on one supervision view per scene: ``view_index`` (B,) int32, or drawn from ``key`` among sup_mask.

    Batch: the pretraining batch (losses.py docstring); gt_points_{cfg.chamfer_stage} / gt_mask_* are optional and
    only feed the 'cd' metric (Chamfer-L2 of the centres, m^2, no gradient). ``use_render`` must be True (the
    baseline has no other loss). Returns (loss, metrics: 'loss', 'mse', 'psnr', 'ssim', 'cd', 'num_empty').
    """
    if not use_render:
        raise ValueError("the ManiGaussian baseline is trained by rendering only: use_render must be True")
    if view_index is None:
        if key is None:
            raise ValueError("baseline_loss needs a key or a view_index")
        view_index = pick_one_view(batch["sup_mask"], key)
    out = model(batch["rgb"], batch["points"], batch["valid"])
    take = jax.vmap(lambda x, i: x[i][None])
    K = take(batch["sup_K"], view_index)  # (B, 1, 3, 3)
    c2w = take(batch["sup_cam2world"], view_index)
    tgt = take(batch["sup_rgb"], view_index)  # (B, 1, H, W, 3)
    _, _, hs, ws, _ = tgt.shape
    ok = out["aux"]["ok"] & jnp.take_along_axis(batch["sup_mask"].astype(bool), view_index[:, None], 1)[:, 0]
    pmask = jnp.broadcast_to(ok[:, None, None, None], tgt.shape[:-1])
    if "sup_pixel_mask" in batch:
        pmask = pmask & take(batch["sup_pixel_mask"], view_index).astype(bool)
    pred = render_views(render_fn, out["gaussians"], K, c2w, hs, ws, cfg.background)
    loss = mse(pred, tgt, pmask)
    metrics: dict[str, Any] = dict(loss=loss, mse=loss, num_empty=out["aux"]["num_empty"])
    fp = jax.lax.stop_gradient(pred).reshape(-1, hs, ws, 3)
    metrics["psnr"] = mean_psnr(fp, tgt.reshape(-1, hs, ws, 3), pmask.reshape(-1, hs, ws))
    if cfg.log_ssim and hs >= 11 and ws >= 11:
        s = ssim(fp, tgt.reshape(-1, hs, ws, 3))
        metrics["ssim"] = jnp.sum(s * ok) / jnp.maximum(jnp.sum(ok), 1)
    gk = f"gt_points_{cfg.chamfer_stage}"
    if gk in batch:
        gm = batch.get(f"gt_mask_{cfg.chamfer_stage}", jnp.ones(batch[gk].shape[:2], bool))
        cd = jax.vmap(geo.chamfer_l2)(jax.lax.stop_gradient(out["points"]), batch[gk], out["point_mask"], gm)
        metrics["cd"] = jnp.sum(cd * ok) / jnp.maximum(jnp.sum(ok), 1)
    return loss, metrics
