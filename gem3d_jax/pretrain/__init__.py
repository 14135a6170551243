"""GEM3D pretraining (paper §3.1): the model (extractor -> seeds -> Snowflake points -> Gaussians), its losses,
functional train steps and the ManiGaussian-style reconstruction baseline."""

from __future__ import annotations

from gem3d_jax.pretrain.baseline import BaselineConfig, ManiGaussianBaseline, baseline_loss, pick_one_view
from gem3d_jax.pretrain.losses import (
    TrainState,
    chamfer_loss,
    focal_photometric_loss,
    init_train_state,
    make_train_step,
    mse,
    pretrain_loss,
    psnr,
    render_enabled,
    render_views,
    repeats_at,
    select_views,
    ssim,
    supervision_view_mask,
    validate_batch,
    vmap_render,
)
from gem3d_jax.pretrain.model import (
    GEM3D,
    Encoder2DConfig,
    Extractor3D,
    Extractor3DConfig,
    GaussianConfig,
    GaussianHead,
    GEM3DConfig,
    LossConfig,
    PointDecoder,
    ReconstructorConfig,
    SeedGenerator,
    trainable_filter,
)

__all__ = [
    "GEM3DConfig", "Encoder2DConfig", "Extractor3DConfig", "ReconstructorConfig", "GaussianConfig", "LossConfig",
    "GEM3D", "Extractor3D", "SeedGenerator", "PointDecoder", "GaussianHead", "trainable_filter",
    "chamfer_loss", "focal_photometric_loss", "mse", "psnr", "ssim", "render_views", "vmap_render", "pretrain_loss",
    "validate_batch", "supervision_view_mask", "select_views", "render_enabled", "repeats_at",
    "TrainState", "init_train_state", "make_train_step",
    "BaselineConfig", "ManiGaussianBaseline", "baseline_loss", "pick_one_view",
]
