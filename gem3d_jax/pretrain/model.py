"""GEM3D's pretraining network (paper §3.1, App. A; lineage §1.4–§1.7, §9.2).

    rgb, points, valid (single view)  --Extractor3D-->  F (B, D, D, D, 128)
    voxel queries (d^3) --coarse cross-attn over AdaptiveAvgPool(F, d)--> --DCA over F--> MLP --> seeds P0 (d^3)
    P0 --SPD--> P1 --SPD--> P2 --SPD--> P3   (parents sample F trilinearly; context carried between stages)
    Gaussians: centres = P3, ResNetFC(trilinear F(P3), PE(xyz)) -> colour, opacity, rotation, scale

Every module takes a leading batch axis B; single-scene geometry (FPS, voxelisation, trilinear sampling, kNN)
is vmapped inside. Configs are frozen dataclasses; every field the paper leaves open says so in its comment
("paper: not given") with our value and why. ``GEM3DConfig.tiny()`` is the test / CPU size; the lead's presets
build the others. Seeds and points are world metres throughout.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from envs import workspace
from gem3d_jax import geometry as geo
from gem3d_jax.nn.attention import AttentionBlock
from gem3d_jax.nn.deformable import DeformableCrossAttention3D
from gem3d_jax.nn.dinov2 import DinoV2ViTS14
from gem3d_jax.nn.encoders2d import DinoV2Encoder, SmallCNN
from gem3d_jax.nn.layers import MLP, pe_dim, positional_encoding, scaled_init
from gem3d_jax.nn.resnetfc import ResNetFC
from gem3d_jax.nn.spd import SPD
from gem3d_jax.nn.unet3d import UNet3D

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
    "trainable_filter",
    "gaussians_class",
]


def gaussians_class():
    """The renderer's ``Gaussians`` pytree (imported lazily: the splatting package is optional at import time)."""
    try:
        from gem3d_jax.splat import Gaussians  # type: ignore[attr-defined]
    except ImportError:
        from gem3d_jax.splat.types import Gaussians
    return Gaussians


def _check_positive(name: str, value, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or (value < 0 if allow_zero else value <= 0):
        raise ValueError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


# ---------------------------------------------------------------------------------------------------------------
# Configs


@dataclass(frozen=True)
class Encoder2DConfig:
    """The 2D encoder that gives per-pixel features (paper: frozen DINOv2 ViT-S/14, 384-d).

    kind: 'cnn' (default: ``SmallCNN`` trained with the pretraining losses, because no weights can be downloaded;
      DESIGN.md) or 'dinov2' (frozen ViT-S/14; load the user's weights file with ``load_dinov2_file``).
    out_dim: CNN feature width C (paper: 384 DINOv2 channels; ours 32: the CNN is trained from scratch and the
      feature volume is D^3 x C, so C drives memory). Ignored for 'dinov2' (384).
    cnn_width: CNN channels at full resolution (not given; 32).
    dino_image_size: side the image is resized to for the ViT (not given; 224 = 16 x 16 patches).
    dino_freeze: keep the ViT frozen (paper: frozen).
    """

    kind: str = "cnn"
    out_dim: int = 32
    cnn_width: int = 32
    dino_image_size: int = 224
    dino_freeze: bool = True

    def __post_init__(self):
        if self.kind not in ("cnn", "dinov2"):
            raise ValueError(f"Encoder2DConfig.kind must be 'cnn' or 'dinov2', got {self.kind!r}")
        _check_positive("Encoder2DConfig.out_dim", self.out_dim)
        _check_positive("Encoder2DConfig.cnn_width", self.cnn_width)

    @property
    def feature_dim(self) -> int:
        """C of the per-pixel features for the standard models (ViT-S/14: 384); the extractor reads the encoder's."""
        return 384 if self.kind == "dinov2" else self.out_dim


@dataclass(frozen=True)
class Extractor3DConfig:
    """The 3D feature extractor (Alg. 1): 2D features -> points -> voxels -> fusion 3D U-Net -> F.

    D: voxel grid side (paper 100; default 48: 1.33 cm voxels over our 0.64 m box, lineage §9.1).
    bounds: (x0, y0, z0, x1, y1, z1) metres (paper: RLBench box; ours ``envs.workspace.SCENE_BOUNDS``).
    fps_sample_num: N, FPS size of the cropped input cloud (paper 512; we read 'fps_sample_num' as N, lineage §1.2).
    min_points: a scene with fewer cropped points is 'empty': its F is zeroed and it is counted (not given; 8).
    unet_channels: U-Net widths, finest first (paper: not given; GNFactor's [8, 16, 32, 64]).
    feat_dim: channels of F (paper 128).
    unet_upsample: 'trilinear' | 'nearest' (resize + conv instead of ConvTranspose3d, kernels.md §5).
    norm_groups: GroupNorm groups in the CNN / U-Net (not given; 4).
    encoder2d: see ``Encoder2DConfig``.
    """

    D: int = 48
    bounds: tuple[float, float, float, float, float, float] = workspace.SCENE_BOUNDS
    fps_sample_num: int = 2048
    min_points: int = 8
    unet_channels: tuple[int, ...] = (8, 16, 32, 64)
    feat_dim: int = 128
    unet_upsample: str = "trilinear"
    norm_groups: int = 4
    encoder2d: Encoder2DConfig = field(default_factory=Encoder2DConfig)

    def __post_init__(self):
        _check_positive("Extractor3DConfig.D", self.D)
        _check_positive("Extractor3DConfig.fps_sample_num", self.fps_sample_num)
        _check_positive("Extractor3DConfig.feat_dim", self.feat_dim)
        _check_positive("Extractor3DConfig.min_points", self.min_points, allow_zero=True)
        b = np.asarray(self.bounds, np.float64)
        if b.shape != (6,) or not np.all(np.isfinite(b)) or np.any(b[3:] <= b[:3]):
            raise ValueError(f"Extractor3DConfig.bounds must be 6 finite numbers with max > min, got {self.bounds}")

    def bounds_array(self) -> np.ndarray:
        """(2, 3) float32: row 0 the min corner, row 1 the max corner."""
        return np.asarray(self.bounds, np.float32).reshape(2, 3)


@dataclass(frozen=True)
class ReconstructorConfig:
    """Seeds (Alg. 2) and Snowflake point recovery (§3.1.2).

    d: seed grid side, d^3 learnable voxel queries / seeds (paper 7 -> 343).
    query_dim: query width (paper 128).
    coarse_heads / coarse_layers: the coarse cross-attention to AdaptiveAvgPool(F, d) (not given; 4 heads, 1 layer).
    use_dca: the 3D deformable cross-attention; False = the paper's 'w/o DCA' ablation: plain cross-attention
      from the queries to F average-pooled to ``nodca_pool``^3 tokens (not given; 2d, i.e. 14^3 at d=7).
    dca_heads / dca_points / dca_layers: (not given; VoxFormer's 8 heads x 8 points, 1 layer).
    dca_offset_range: offset bound in coarse cells (not given; 1.0 = the query's own cell and half its neighbours).
    cpb_hidden / cpb_scale: log-CPB MLP width and displacement factor (DAT: 32, 4.0).
    ffn_mult: FFN width multiple in the attention blocks (not given; 2).
    use_snowflake: the three SPD stages; False = the 'w/o Snowflake' ablation: one MLP maps every seed token
      (+ its F sample) to all prod(up_factors) children at once, offsets bounded by sum(disp_scales).
    up_factors: r per SPD stage (not given; (2, 2, 4): 343 -> 686 -> 1372 -> 5488 points at d=7).
    disp_scales: displacement bound per stage, metres (not given; 6, 3, 1.5 cm: about the coarse-cell size / r,
      shrinking by 2 per stage like the point spacing).
    spd_dim: SPD / skip-transformer width (SnowflakeNet 128; ours 96 keeps the default model under 2M parameters,
      8 MiB of float32; the decoder is ~45% of the model).
    n_knn: skip-transformer neighbours (SnowflakeNet 16).
    knn_pos_scale: the skip-transformer sees box-normalised positions times this (not given; 10).
    merge_input: SnowflakeNet's seed merge: the d^3 generated seeds and the observed (FPS-sampled input) points
      are pooled and farthest-point-sampled back to d^3 seeds before the SPD stages; an observed seed carries the
      token of its nearest generated seed. GEM3D's Alg. 2 is silent; without it the tiny CPU preset's
      reconstruction stays input-independent (a mean scene) for its whole run, so we follow SnowflakeNet.
    """

    d: int = 7
    query_dim: int = 128
    coarse_heads: int = 4
    coarse_layers: int = 1
    use_dca: bool = True
    dca_heads: int = 8
    dca_points: int = 8
    dca_layers: int = 1
    dca_offset_range: float = 1.0
    cpb_hidden: int = 32
    cpb_scale: float = 4.0
    nodca_pool: int | None = None
    ffn_mult: int = 2
    use_snowflake: bool = True
    up_factors: tuple[int, ...] = (2, 2, 4)
    disp_scales: tuple[float, ...] = (0.06, 0.03, 0.015)
    spd_dim: int = 96
    n_knn: int = 16
    knn_pos_scale: float = 10.0
    merge_input: bool = True

    def __post_init__(self):
        _check_positive("ReconstructorConfig.d", self.d)
        if len(self.up_factors) != len(self.disp_scales):
            raise ValueError(f"up_factors {self.up_factors} and disp_scales {self.disp_scales} differ in length")
        for r in self.up_factors:
            if not isinstance(r, (int, np.integer)) or r < 1:
                raise ValueError(f"up_factors must be positive ints, got {self.up_factors}")
        for s in self.disp_scales:
            _check_positive("ReconstructorConfig.disp_scales[i]", s)
        if self.query_dim % self.dca_heads or self.query_dim % self.coarse_heads:
            raise ValueError(f"query_dim {self.query_dim} must be divisible by dca_heads {self.dca_heads} "
                             f"and coarse_heads {self.coarse_heads}")

    @property
    def num_seeds(self) -> int:
        return self.d ** 3

    @property
    def stage_sizes(self) -> tuple[int, ...]:
        """Point counts of the seeds and every SPD stage, e.g. (343, 686, 1372, 5488)."""
        sizes = [self.num_seeds]
        for r in self.up_factors:
            sizes.append(sizes[-1] * int(r))
        return tuple(sizes)

    @property
    def stage_ids(self) -> tuple[int, ...]:
        """Indices (into ``stage_sizes`` / the batch's gt_points_i) of the point sets the model predicts."""
        n = len(self.up_factors)
        return tuple(range(n + 1)) if self.use_snowflake else (0, n)


@dataclass(frozen=True)
class GaussianConfig:
    """The Gaussian regressor (ResNetFC on trilinear F + PE(xyz)), §3.1.3.

    hidden / n_blocks / combine_layer: ResNetFC size (ManiGaussian 512 / 5 / 3; ours 128 / 4 / 3 for the size budget).
    pe_freqs / pe_factor: positional encoding of box-normalised [0, 1] xyz (ManiGaussian 6 / 1.5 -> 39 dims).
    colour: sigmoid RGB, view-independent (paper: not given; ManiGaussian SH degree 1. RGB keeps both methods
      comparable and SH-1 buys little with 8 nearby views).
    opacity_bias: initial opacity logit (-2.0 -> 0.12, Splatter Image / ManiGaussian).
    scale_min / scale_max / scale_init: scale = min + (max - min) sigmoid(raw), metres (not given;
      a bounded sigmoid instead of ManiGaussian's exp + clamp_max(0.05), which has no gradient above the clamp;
      max 0.05 as ManiGaussian's clamp, init 1 cm ~ the final point spacing).
    out_gain: LeCun-normal gain of the output layer, so that initial outputs are dominated by their biases.
    """

    hidden: int = 128
    n_blocks: int = 4
    combine_layer: int = 3
    pe_freqs: int = 6
    pe_factor: float = 1.5
    opacity_bias: float = -2.0
    scale_min: float = 5e-4
    scale_max: float = 0.05
    scale_init: float = 0.01
    out_gain: float = 0.1

    def __post_init__(self):
        if not 0 < self.scale_min < self.scale_init < self.scale_max:
            raise ValueError(f"need 0 < scale_min < scale_init < scale_max, got "
                             f"{self.scale_min}, {self.scale_init}, {self.scale_max}")


@dataclass(frozen=True)
class LossConfig:
    """Loss terms and weights (§3.1, App. A.3).

    rec_weight / rend_weight: L = rec_weight * L_rec + rend_weight * L_rend (paper: not given). L_rec is the sum over
      the 4 point sets of Chamfer-L2 in m^2; at ~1 cm accuracy it is ~1e-3 in total, a converged photometric MSE is
      ~1e-3 too, so 10 : 1 keeps geometry the stronger term once rendering starts.
    focal_gamma: exponent of the focal photometric weights (paper: not given; 1.0; 0 = plain MSE, the 'w/o focal'
      ablation). Our interpretation: w = (|e| / max|e|)^gamma per image, detached (DESIGN.md, lineage §7).
    render_delta: steps with rendering off at the start (paper 40K of 100K; the trainer uses it).
    repeat_schedule: k consecutive steps per scene, stepped through in equal fractions of training (paper [4,3,2,1]).
    background: RGB the splats are composited over (ManiGaussian: black); set it to the envs renderer's.
    log_ssim: also log SSIM of the rendered views (metric only, no gradient).
    """

    rec_weight: float = 10.0
    rend_weight: float = 1.0
    focal_gamma: float = 1.0
    render_delta: int = 40_000
    repeat_schedule: tuple[int, ...] = (4, 3, 2, 1)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    log_ssim: bool = True

    def __post_init__(self):
        _check_positive("LossConfig.rec_weight", self.rec_weight, allow_zero=True)
        _check_positive("LossConfig.rend_weight", self.rend_weight, allow_zero=True)
        _check_positive("LossConfig.focal_gamma", self.focal_gamma, allow_zero=True)


@dataclass(frozen=True)
class GEM3DConfig:
    """Everything of the pretraining model and its loss. ``D`` / ``bounds`` / ``bounds_array()`` delegate to the
    extractor (the policy checks its teacher through them)."""

    extractor: Extractor3DConfig = field(default_factory=Extractor3DConfig)
    recon: ReconstructorConfig = field(default_factory=ReconstructorConfig)
    gaussians: GaussianConfig = field(default_factory=GaussianConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    @property
    def D(self) -> int:
        return self.extractor.D

    @property
    def bounds(self) -> tuple[float, ...]:
        return self.extractor.bounds

    def bounds_array(self) -> np.ndarray:
        return self.extractor.bounds_array()

    @property
    def stage_sizes(self) -> tuple[int, ...]:
        return self.recon.stage_sizes

    def replace(self, **kw) -> "GEM3DConfig":
        return dataclasses.replace(self, **kw)

    @classmethod
    def tiny(cls, **overrides) -> "GEM3DConfig":
        """CPU / test size: D = 16, N = 256 input points, 27 seeds -> 54 -> 108 -> 216 points, widths 8-32."""
        cfg = cls(
            extractor=Extractor3DConfig(
                D=16, fps_sample_num=256, min_points=4, unet_channels=(4, 8, 16), feat_dim=32,
                encoder2d=Encoder2DConfig(out_dim=8, cnn_width=8),
            ),
            recon=ReconstructorConfig(
                d=3, query_dim=32, coarse_heads=2, dca_heads=2, dca_points=4, up_factors=(2, 2, 2),
                disp_scales=(0.08, 0.04, 0.02), spd_dim=32, n_knn=8,
            ),
            gaussians=GaussianConfig(hidden=32, n_blocks=2, combine_layer=2, scale_init=0.02),
            loss=LossConfig(render_delta=2),
        )
        return dataclasses.replace(cfg, **overrides) if overrides else cfg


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


# ---------------------------------------------------------------------------------------------------------------
# Extractor


class Extractor3D(nnx.Module):
    """The 3D feature extractor: the pretraining backbone, the policy's frozen teacher and the
    'pretrain-finetune' encoder.

    Call: rgb (B, H, W, 3) in [0, 1]; points (B, H, W, 3) world metres (back-projected, possibly SE(3)-augmented by
    the caller); valid (B, H, W) bool (depth hit). Returns F (B, D, D, D, feat_dim) and aux:
      'points' (B, N, 3) the FPS'd cropped cloud, 'point_mask' (B, N) bool, 'point_rgb' (B, N, 3),
      'num_points' (B,) int32 valid points inside the bounds before FPS, 'ok' (B,) bool (num_points >= min_points),
      'num_empty' () int32 count of not-ok scenes, 'occ' (B, D, D, D, 10) the occupancy volume.
    A not-ok scene (crop left fewer than ``min_points``) gets F = 0 exactly and no NaN anywhere.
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
            raise ValueError(f"Extractor3D expects rgb (B,H,W,3), points (B,H,W,3), valid (B,H,W); got "
                             f"{rgb.shape}, {points.shape}, {valid.shape}")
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
                   num_empty=jnp.sum((~ok).astype(jnp.int32)), occ=occ)
        return F, aux


# ---------------------------------------------------------------------------------------------------------------
# Seeds and points


def _logit(u):
    return np.log(u) - np.log1p(-u)


class SeedGenerator(nnx.Module):
    """Learnable voxel queries -> coarse cross-attention -> DCA (or plain cross-attention) -> seed xyz.

    Seed frame (paper: not given): box-normalised u = sigmoid(logit(u_ref) + MLP(token)), mapped into the bounds
    (world = min + u (max - min)), with u_ref the centre of the query's coarse cell: at init every seed sits at its
    cell centre (no collapse to the box centre) and can still reach any point of the box.
    Call: F (B, D, D, D, C) -> seeds (B, d^3, 3) world metres, tokens (B, d^3, query_dim), aux.
    """

    def __init__(self, cfg: ReconstructorConfig, feat_dim: int, bounds: np.ndarray, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, qd = cfg.d, cfg.query_dim
        self.bounds = tuple(float(v) for v in np.asarray(bounds, np.float32).reshape(-1))
        self.queries = nnx.Param(jax.random.normal(rngs.params(), (d ** 3, qd)) * 0.02)
        self.ctx_pos = nnx.Linear(pe_dim(3, 4), feat_dim, rngs=rngs)
        self.coarse = nnx.List([AttentionBlock(qd, feat_dim, cfg.coarse_heads, ffn_mult=cfg.ffn_mult, rngs=rngs)
                                for _ in range(cfg.coarse_layers)])
        if cfg.use_dca:
            self.dca = nnx.List([
                DeformableCrossAttention3D(qd, feat_dim, cfg.dca_heads, cfg.dca_points,
                                           offset_range=cfg.dca_offset_range, cpb_hidden=cfg.cpb_hidden,
                                           cpb_scale=cfg.cpb_scale, ffn_mult=cfg.ffn_mult, rngs=rngs)
                for _ in range(cfg.dca_layers)])
            self.plain = None
        else:
            self.dca = None
            self.plain = AttentionBlock(qd, feat_dim, cfg.dca_heads, ffn_mult=cfg.ffn_mult, rngs=rngs)
        self.head = MLP(qd, [qd], 3, final_kernel_init=scaled_init(0.1), rngs=rngs)

    def _bounds(self):
        return np.asarray(self.bounds, np.float32).reshape(2, 3)

    def reference_points(self) -> np.ndarray:
        """(d^3, 3) world centres of the coarse cells (C order over x, y, z), numpy."""
        b, d = self._bounds(), self.cfg.d
        ijk = np.stack(np.meshgrid(*[np.arange(d)] * 3, indexing="ij"), -1).reshape(-1, 3)
        return (b[0] + (ijk + 0.5) * (b[1] - b[0]) / d).astype(np.float32)

    def _pooled_tokens(self, F: jax.Array, size: int) -> jax.Array:
        b = F.shape[0]
        pooled = geo.adaptive_avg_pool3d(F, size).reshape(b, size ** 3, F.shape[-1])
        ijk = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3)
        u = ((ijk + 0.5) / size).astype(np.float32)
        return pooled + self.ctx_pos(positional_encoding(jnp.asarray(u), 4, 1.0 * math.pi))

    def __call__(self, F: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
        cfg = self.cfg
        b = F.shape[0]
        bounds = self._bounds()
        ref = self.reference_points()
        q = jnp.broadcast_to(self.queries[...].astype(F.dtype), (b, *self.queries.shape))
        ctx = self._pooled_tokens(F, cfg.d)
        for blk in self.coarse:
            q = blk(q, ctx)
        aux: dict = {}
        if self.dca is not None:
            cell = (bounds[1] - bounds[0]) / cfg.d
            for layer in self.dca:
                q, a = layer(q, jnp.asarray(ref), F, bounds, cell)
            aux["dca_sample_points"] = a["sample_points"]
        else:
            q = self.plain(q, self._pooled_tokens(F, cfg.nodca_pool or 2 * cfg.d))
        u_ref = (ref - bounds[0]) / (bounds[1] - bounds[0])
        u = jax.nn.sigmoid(jnp.asarray(_logit(u_ref)) + self.head(q))
        seeds = jnp.asarray(bounds[0]) + u * jnp.asarray(bounds[1] - bounds[0])
        return seeds, q, aux


class PointDecoder(nnx.Module):
    """Seeds -> denser point sets. Snowflake (default): 3 SPD stages; else one MLP (the 'w/o Snowflake' ablation).

    Call: seeds (B, S, 3), tokens (B, S, query_dim), F (B, D, D, D, C) -> tuple of point sets, one per
    ``cfg.stage_ids`` after the seeds (each (B, n_i, 3) world metres).
    """

    def __init__(self, cfg: ReconstructorConfig, feat_dim: int, bounds: np.ndarray, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.bounds = tuple(float(v) for v in np.asarray(bounds, np.float32).reshape(-1))
        if cfg.use_snowflake:
            self.stages = nnx.List([
                SPD(feat_dim, int(r), float(s), dim=cfg.spd_dim, n_knn=cfg.n_knn, pos_scale=cfg.knn_pos_scale,
                    rngs=rngs)
                for r, s in zip(cfg.up_factors, cfg.disp_scales)])
            self.single = None
        else:
            self.stages = None
            self.total_r = int(np.prod(cfg.up_factors))
            self.single = MLP(cfg.query_dim + feat_dim + pe_dim(3, 6), [2 * cfg.spd_dim, 2 * cfg.spd_dim],
                              3 * self.total_r, rngs=rngs)

    def __call__(self, seeds: jax.Array, tokens: jax.Array, F: jax.Array) -> tuple[jax.Array, ...]:
        bounds = np.asarray(self.bounds, np.float32).reshape(2, 3)
        sample = jax.vmap(lambda vol, p: geo.trilinear_sample(vol, p, bounds))
        if self.stages is not None:
            outs, pts, ctx = [], seeds, None
            for spd in self.stages:
                pts, ctx = spd(pts, sample(F, pts), ctx, bounds)
                outs.append(pts)
            return tuple(outs)
        b, s, _ = seeds.shape
        u = (seeds - bounds[0]) / (bounds[1] - bounds[0])
        x = jnp.concatenate([tokens, sample(F, seeds), positional_encoding(u)], -1)
        off = jnp.tanh(self.single(x).reshape(b, s, self.total_r, 3)) * float(sum(self.cfg.disp_scales))
        return ((seeds[:, :, None, :] + off).reshape(b, s * self.total_r, 3),)


# ---------------------------------------------------------------------------------------------------------------
# Gaussians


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
        self.bounds = tuple(float(v) for v in np.asarray(bounds, np.float32).reshape(-1))
        n_out = 11 + (3 if with_offset else 0)
        if scale_mode == "sigmoid":
            s_bias = float(_logit((cfg.scale_init - cfg.scale_min) / (cfg.scale_max - cfg.scale_min)))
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
        bounds = np.asarray(self.bounds, np.float32).reshape(2, 3)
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
        G = gaussians_class()
        return G(means=means, quats=quats, scales=scales, opacities=opac, colors=colors), means


# ---------------------------------------------------------------------------------------------------------------
# The whole model


def merge_partial_input(seeds: jax.Array, tokens: jax.Array, observed: jax.Array, observed_mask: jax.Array
                        ) -> tuple[jax.Array, jax.Array]:
    """SnowflakeNet's seed merge: FPS(generated seeds U observed points) back to S seeds.

    seeds (B, S, 3), tokens (B, S, Q), observed (B, N, 3) world metres with observed_mask (B, N).
    Returns seeds (B, S, 3) and tokens (B, S, Q); an observed point takes the token of its nearest generated seed.
    FPS starts at generated seed 0; the selection carries no gradient, the chosen generated seeds do.
    """
    S = seeds.shape[1]

    def one(s, t, p, m):
        p = jax.lax.stop_gradient(p)
        pool = jnp.concatenate([s, p], 0)
        mask = jnp.concatenate([jnp.ones((S,), bool), m], 0)
        idx, _ = geo.farthest_point_sample(jax.lax.stop_gradient(pool), mask, S)
        near = geo.nearest_index(p, s)
        return pool[idx], jnp.concatenate([t, t[near]], 0)[idx]

    return jax.vmap(one)(seeds, tokens, observed, observed_mask)


class GEM3D(nnx.Module):
    """GEM3D pretraining model: Extractor3D + SeedGenerator + PointDecoder + GaussianHead.

    Call: rgb (B, H, W, 3) in [0, 1], points (B, H, W, 3) world metres, valid (B, H, W) bool;
      with_gaussians (static): also predict Gaussians (False in the geometry-only phase: no compute, no gradient).
    Returns a dict:
      'F' (B, D, D, D, feat_dim); 'points' tuple of (B, n_i, 3) world metres, one per ``cfg.recon.stage_ids``
      (seeds first; 4 sets with Snowflake, 2 without); 'gaussians' Gaussians with (B, N_final, ...) leaves or None;
      'aux' the extractor's aux dict (+ 'dca_sample_points' with DCA).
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
