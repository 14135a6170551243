"""GEM3D pretraining (paper §3.1): the model (extractor -> seeds -> Snowflake points -> Gaussians), its losses,
functional train steps and the ManiGaussian-style reconstruction baseline.

Modules: ``config`` (the model's dataclasses; no jax), ``extractor``, ``reconstruction``, ``gaussian_head``,
``model`` (``GEM3D``), ``losses``, ``baseline``, ``data``, ``train``, ``evaluate``. The names below are re-exported
lazily (each module is imported on first use), so that ``gem3d_jax.pretrain.config`` can be read without jax.
"""

from __future__ import annotations

from gem3d_jax._lazy import lazy_exports

_EXPORTS: dict[str, tuple[str, ...]] = {
    "baseline": ("BaselineConfig", "ManiGaussianBaseline", "baseline_loss", "pick_one_view"),
    "config": ("Encoder2DConfig", "Extractor3DConfig", "GaussianConfig", "GEM3DConfig", "LossConfig",
               "ReconstructorConfig"),
    "losses": ("TrainState", "chamfer_loss", "focal_photometric_loss", "init_train_state", "make_train_step", "mse",
               "pretrain_loss", "render_enabled", "render_views", "repeats_at", "select_views",
               "supervision_view_mask", "validate_batch", "vmap_render"),
    "model": ("GEM3D", "Extractor3D", "GaussianHead", "PointDecoder", "SeedGenerator", "trainable_filter"),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())
