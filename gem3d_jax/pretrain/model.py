"""GEM3D's pretraining network (paper §3.1, App. A; docs/PAPER.md §1.4-§1.7, §9).

    rgb, points, valid (single view)  --Extractor3D-->  F (B, D, D, D, 128)
    voxel queries (d^3) --coarse cross-attn over AdaptiveAvgPool(F, d)--> --DCA over F--> MLP --> seeds P0 (d^3)
    P0 --SPD--> P1 --SPD--> P2 --SPD--> P3   (parents sample F trilinearly; context carried between stages)
    Gaussians: centres = P3, ResNetFC(trilinear F(P3), PE(xyz)) -> colour, opacity, rotation, scale

The parts live in ``config`` (the dataclasses), ``extractor``, ``reconstruction`` (seeds, Snowflake decoder, seed
merge) and ``gaussian_head``; this module assembles them into ``GEM3D`` and re-exports them, so
``from gem3d_jax.pretrain.model import GEM3DConfig, Extractor3D, ...`` keeps working. Every module takes a leading
batch axis B; single-scene geometry (FPS, voxelisation, trilinear sampling, kNN) is vmapped inside. Seeds and points
are world metres throughout.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import nnx

from gem3d_jax.nn.dinov2 import DinoV2ViTS14
from gem3d_jax.pretrain.config import (
    Encoder2DConfig,
    Extractor3DConfig,
    GaussianConfig,
    GEM3DConfig,
    LossConfig,
    ReconstructorConfig,
)
from gem3d_jax.pretrain.extractor import Extractor3D
from gem3d_jax.pretrain.gaussian_head import GaussianHead
from gem3d_jax.pretrain.reconstruction import PointDecoder, SeedGenerator, merge_partial_input

__all__ = [
    "Encoder2DConfig",
    "Extractor3DConfig",
    "ReconstructorConfig",
    "GaussianConfig",
    "LossConfig",
    "GEM3DConfig",
    "Extractor3D",
    "SeedGenerator",
    "PointDecoder",
    "GaussianHead",
    "GEM3D",
    "merge_partial_input",
    "trainable_filter",
]


def trainable_filter(model_or_cfg: Any = None):
    """NNX filter of the trainable parameters: every ``nnx.Param`` except a frozen DINOv2 ViT's (path 'vit').

    Use it in ``nnx.split(model, trainable_filter(cfg), ...)`` so that AdamW (weight decay included) never
    touches frozen weights."""
    cfg = model_or_cfg.cfg if isinstance(model_or_cfg, nnx.Module) and hasattr(model_or_cfg, "cfg") else model_or_cfg
    enc = None
    if isinstance(cfg, GEM3DConfig):
        enc = cfg.extractor.encoder2d
    elif isinstance(cfg, Extractor3DConfig):
        enc = cfg.encoder2d
    elif cfg is not None and hasattr(cfg, "extractor"):
        enc = cfg.extractor.encoder2d
    if enc is not None and enc.kind == "dinov2" and enc.dino_freeze:
        return nnx.All(nnx.Param, nnx.Not(nnx.PathContains("vit")))
    return nnx.Param


class GEM3D(nnx.Module):
    """GEM3D pretraining model: Extractor3D + SeedGenerator + PointDecoder + GaussianHead.

    Call: rgb (B, H, W, 3) in [0, 1], points (B, H, W, 3) world metres, valid (B, H, W) bool;
      with_gaussians (static): also predict Gaussians (False in the geometry-only phase: no compute, no gradient).
    Returns a dict:
      'F' (B, D, D, D, feat_dim); 'points' tuple of (B, n_i, 3) world metres, one per ``cfg.recon.stage_ids``
      (seeds first; 4 sets with Snowflake, 2 without); 'gaussians' Gaussians with (B, N_final, ...) leaves or None;
      'aux' the extractor's aux dict (+ 'dca_sample_points' with DCA; 'bad_input' (B,) flags non-finite input).
    Concrete (un-jitted) input is checked first by the extractor: a NaN pixel or point raises InputError naming the
    frame (gem3d_jax/inputs.py lists which paths check).
    """

    def __init__(self, cfg: GEM3DConfig, *, dino: DinoV2ViTS14 | None = None, rngs: nnx.Rngs):
        self.cfg = cfg
        bounds = cfg.bounds_array()
        fd = cfg.extractor.feat_dim
        self.extractor = Extractor3D(cfg.extractor, dino=dino, rngs=rngs)
        self.seeds = SeedGenerator(cfg.recon, fd, bounds, rngs=rngs)
        self.decoder = PointDecoder(cfg.recon, fd, bounds, rngs=rngs)
        self.gaussian_head = GaussianHead(cfg.gaussians, fd, bounds, rngs=rngs)

    @property
    def stage_ids(self) -> tuple[int, ...]:
        return self.cfg.recon.stage_ids

    def __call__(self, rgb: jax.Array, points: jax.Array, valid: jax.Array, *, with_gaussians: bool = True) -> dict:
        F, aux = self.extractor(rgb, points, valid)
        seeds, tokens, saux = self.seeds(F)
        aux = {**aux, **saux}
        if self.cfg.recon.merge_input:
            seeds, tokens = merge_partial_input(seeds, tokens, aux["points"], aux["point_mask"])
        pts = (seeds, *self.decoder(seeds, tokens, F))
        gauss = self.gaussian_head(pts[-1], F)[0] if with_gaussians else None
        return dict(F=F, points=pts, gaussians=gauss, aux=aux)
