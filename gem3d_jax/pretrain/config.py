"""Configuration of GEM3D's pretraining model and loss (paper §3.1, App. A; docs/PAPER.md §1.2-§1.8, §9).

Frozen dataclasses, one per part: ``Encoder2DConfig`` (2D features), ``Extractor3DConfig`` (Alg. 1),
``ReconstructorConfig`` (seeds and Snowflake point recovery), ``GaussianConfig`` (the Gaussian regressor),
``LossConfig`` (loss terms, weights, schedules) and ``GEM3DConfig`` (all of them). Every field the paper leaves open
says so in its comment ("paper: not given") with our value and why (docs/PAPER.md §8 lists them). This module
imports no jax (command-line ``--help`` stays fast). Also here: ``BaselineConfig`` (the ManiGaussian-style
reconstruction baseline) and the run schema ``PretrainRun`` with its parts (data, splatting, training loop); the
presets are built in ``experiments/configs.py``.

Every class declares its fields' domains (``_domains``, see ``gem3d_jax.config``) and checks them, with its own
cross-field rules, whenever it is built; :func:`validate` holds the rules that span a whole run (image size against
the extractor, rendering schedule against the training length) and runs when a ``PretrainRun`` is built or loaded.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field

import numpy as np

from envs import workspace
from envs.tasks import LOADABLE as _TASKS
from envs.tasks import PRETRAIN_TASKS as _PRETRAIN_TASKS
from gem3d_jax.config import (BOUNDS, FLAG, IMAGE_SIDE, LR, SEED, Checked, CollectConfig, Domain, count, number,
                              one_of, optional, seq, text)
from gem3d_jax.errors import ConfigError, ConfigWarning
from gem3d_jax.geometry.bounds import bounds_array

__all__ = ["Encoder2DConfig", "Extractor3DConfig", "ReconstructorConfig", "GaussianConfig", "LossConfig",
           "GEM3DConfig", "BaselineConfig", "PretrainDataConfig", "SplatConfig", "PretrainTrainConfig", "PretrainRun",
           "validate"]

RGB = seq(number(0.0, 1.0), length=3)


@dataclass(frozen=True)
class Encoder2DConfig(Checked):
    """The 2D encoder that gives per-pixel features (paper: frozen DINOv2 ViT-S/14, 384-d).

    kind: 'cnn' (default: ``SmallCNN`` trained with the pretraining losses, because no weights can be downloaded;
      docs/PAPER.md §8) or 'dinov2' (frozen ViT-S/14; load the user's weights file with ``load_dinov2_file``).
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

    # dino_image_size: 14 to 1792 px (1792: ManiGaussian's DINOv2 option), a multiple of the ViT's 14-px patch
    _domains = dict(kind=one_of("cnn", "dinov2"), out_dim=count(), cnn_width=count(), dino_image_size=count(14, 1792),
                    dino_freeze=FLAG)

    def _rules(self) -> None:
        if self.dino_image_size % 14:
            raise ConfigError("Encoder2DConfig.dino_image_size", self.dino_image_size,
                              "must be a multiple of 14 (the ViT-S/14 patch)")

    @property
    def feature_dim(self) -> int:
        """C of the per-pixel features for the standard models (ViT-S/14: 384); the extractor reads the encoder's."""
        return 384 if self.kind == "dinov2" else self.out_dim


@dataclass(frozen=True)
class Extractor3DConfig(Checked):
    """The 3D feature extractor (Alg. 1): 2D features -> points -> voxels -> fusion 3D U-Net -> F.

    D: voxel grid side (paper 100; default 48: 1.33 cm voxels over our 0.64 m box, docs/PAPER.md §9).
    bounds: (x0, y0, z0, x1, y1, z1) metres (paper: RLBench box; ours ``envs.workspace.SCENE_BOUNDS``).
    fps_sample_num: N, FPS size of the cropped input cloud (paper 512; we read 'fps_sample_num' as N,
      docs/PAPER.md §1.2).
    min_points: a scene with fewer cropped points is 'empty': its F is zeroed and it is counted (not given; 8).
    unet_channels: U-Net widths, finest first (paper: not given; GNFactor's [8, 16, 32, 64]).
    feat_dim: channels of F (paper 128).
    unet_upsample: 'trilinear' | 'nearest' (resize + conv instead of ConvTranspose3d, docs/ARCHITECTURE.md §5.2).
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

    # D: 4 to 160 (paper 100; the D^3 x feat_dim float32 volume is 2 GB per scene at 160 and feat_dim 128)
    _domains = dict(D=count(4, 160), bounds=BOUNDS, fps_sample_num=count(), min_points=count(0),
                    unet_channels=seq(count(), min_len=1, max_len=6), feat_dim=count(),
                    unet_upsample=one_of("trilinear", "nearest"), norm_groups=count())

    def _rules(self) -> None:
        if self.min_points > self.fps_sample_num:
            raise ConfigError("Extractor3DConfig.min_points", self.min_points,
                              f"must be <= fps_sample_num={self.fps_sample_num} (else every scene counts as empty)")

    def bounds_array(self) -> np.ndarray:
        """(2, 3) float32: row 0 the min corner, row 1 the max corner."""
        return bounds_array(self.bounds)


@dataclass(frozen=True)
class ReconstructorConfig(Checked):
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

    # d: 1 to 16 seeds per side (paper 7: 343 seeds; 16^3 = 4096 queries attend over F); up_factors 1 to 8 per stage
    _domains = dict(d=count(1, 16), query_dim=count(), coarse_heads=count(), coarse_layers=count(0), use_dca=FLAG,
                    dca_heads=count(), dca_points=count(), dca_layers=count(0),
                    dca_offset_range=number(0.0, lo_open=True),
                    cpb_hidden=count(), cpb_scale=number(0.0, lo_open=True), nodca_pool=optional(count()),
                    ffn_mult=count(), use_snowflake=FLAG, up_factors=seq(count(1, 8), max_len=4),
                    disp_scales=seq(number(0.0, lo_open=True), max_len=4), spd_dim=count(), n_knn=count(),
                    knn_pos_scale=number(0.0, lo_open=True), merge_input=FLAG)

    def _rules(self) -> None:
        if len(self.up_factors) != len(self.disp_scales):
            raise ConfigError("ReconstructorConfig.up_factors", self.up_factors,
                              f"must have as many stages as disp_scales {self.disp_scales}")
        for heads in ("dca_heads", "coarse_heads"):
            if self.query_dim % getattr(self, heads):
                raise ConfigError("ReconstructorConfig.query_dim", self.query_dim,
                                  f"must be divisible by {heads}={getattr(self, heads)}")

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
class GaussianConfig(Checked):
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

    _domains = dict(hidden=count(), n_blocks=count(), combine_layer=count(0), pe_freqs=count(0, 16),
                    pe_factor=number(0.0, lo_open=True), opacity_bias=number(-20.0, 20.0),
                    scale_min=number(0.0, 1.0, lo_open=True), scale_max=number(0.0, 1.0, lo_open=True),
                    scale_init=number(0.0, 1.0, lo_open=True), out_gain=number(0.0))

    def _rules(self) -> None:
        if not self.scale_min < self.scale_init < self.scale_max:
            raise ConfigError("GaussianConfig.scale_init", self.scale_init, f"must lie strictly between scale_min="
                              f"{self.scale_min} and scale_max={self.scale_max}")


@dataclass(frozen=True)
class LossConfig(Checked):
    """Loss terms and weights (§3.1, App. A.3).

    rec_weight / rend_weight: L = rec_weight * L_rec + rend_weight * L_rend (paper: not given). L_rec is the sum over
      the 4 point sets of Chamfer-L2 in m^2; at ~1 cm accuracy it is ~1e-3 in total, a converged photometric MSE is
      ~1e-3 too, so 10 : 1 keeps geometry the stronger term once rendering starts.
    focal_gamma: exponent of the focal photometric weights (paper: not given; 1.0; 0 = plain MSE, the 'w/o focal'
      ablation). Our interpretation: w = (|e| / max|e|)^gamma per image, detached (docs/PAPER.md §7).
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

    _domains = dict(rec_weight=number(0.0), rend_weight=number(0.0), focal_gamma=number(0.0, 10.0),
                    render_delta=count(0), repeat_schedule=seq(count(1, 64), max_len=16), background=RGB,
                    log_ssim=FLAG)

    def _rules(self) -> None:
        if self.rec_weight == 0 and self.rend_weight == 0:
            raise ConfigError("LossConfig.rec_weight", self.rec_weight, "and rend_weight may not both be 0 (no loss)")


@dataclass(frozen=True)
class GEM3DConfig(Checked):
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


# --------------------------------------------------------------------------------------------------------- baseline


@dataclass(frozen=True)
class BaselineConfig(Checked):
    """extractor: as GEM3D's (share it for a fair comparison). gaussians: the ResNetFC head (ManiGaussian 512 hidden,
    5 blocks; scale_max 0.05 is its clamp, scale_init 0.02 its bias). background: compositing colour.
    chamfer_stage: which gt_points_i its centres are compared with in the metrics (the densest, 3)."""

    extractor: Extractor3DConfig = field(default_factory=Extractor3DConfig)
    gaussians: GaussianConfig = field(default_factory=lambda: GaussianConfig(scale_init=0.02))
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    chamfer_stage: int = 3
    log_ssim: bool = True

    _domains = dict(background=RGB, chamfer_stage=count(0, 4), log_ssim=FLAG)

    @property
    def D(self) -> int:
        return self.extractor.D

    @property
    def bounds(self):
        return self.extractor.bounds

    def bounds_array(self) -> np.ndarray:
        return self.extractor.bounds_array()

    @classmethod
    def from_gem3d(cls, gem3d_cfg, **overrides) -> "BaselineConfig":
        """The baseline matching a GEM3DConfig (same extractor, same Gaussian head size and background)."""
        g = dataclasses.replace(gem3d_cfg.gaussians, scale_init=min(0.02, 0.5 * gem3d_cfg.gaussians.scale_max))
        cfg = cls(extractor=gem3d_cfg.extractor, gaussians=g, background=gem3d_cfg.loss.background,
                  log_ssim=gem3d_cfg.loss.log_ssim)
        return dataclasses.replace(cfg, **overrides) if overrides else cfg


# --------------------------------------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class PretrainDataConfig(Checked):
    """Where the episodes are and how frames are used."""

    root: str = "data/pretrain"  # episodes root (root/<task>/episode_*.npz, surround8 rig)
    # the paper's nine pretraining scenes, one task each (envs.tasks.PRETRAIN_TASKS); the tiny and small presets name
    # their own (one and three scenes: CI minutes, and reproducible committed CPU results)
    tasks: tuple[str, ...] = _PRETRAIN_TASKS
    input_views: str = "all"  # 'all' = front + 8 surrounding (paper: sampled from the recorded views) | 'front'
    num_sup_views: int = 8  # supervision views per step: 8 / 4 / 2 (evenly spread), 0 = no splatting
    heldout_episodes: int = 2  # per task, the last episodes (by file order) are held out for evaluation
    fps_pool: int = 16384  # fused cloud is randomly subsampled to this before FPS (cost bound)

    _domains = dict(root=text(nonempty=True), tasks=seq(one_of(*_TASKS)), input_views=one_of("all", "front"),
                    num_sup_views=count(0, 8), heldout_episodes=count(0), fps_pool=count())


@dataclass(frozen=True)
class SplatConfig(Checked):
    backend: str = "auto"  # 'auto' (GPU kernel where it runs, else tiled XLA) | 'tiled' | 'pallas' | 'dense'
    tile_capacity: int = 1024  # Gaussians per 16x16 tile list (overflow drops the farthest; counted)

    _domains = dict(backend=one_of("auto", "tiled", "pallas", "dense"), tile_capacity=count(1, 1 << 20))


@dataclass(frozen=True)
class PretrainTrainConfig(Checked):
    steps: int = 2000
    batch_size: int = 1  # per device (paper: 1); the global batch is batch_size x devices
    devices: int = 0  # data-parallel devices; 0 = all visible
    fast_compile: bool = True  # on CPU only: XLA backend optimisation level 0 (compiles ~5x faster)
    lr: float = 1e-4  # paper: AdamW 1e-4
    weight_decay: float = 1e-4  # paper: not given (optax's AdamW default)
    repeats: tuple[int, ...] = (4, 3, 2, 1)  # paper: k consecutive steps per scene
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 500
    eval_frames: int = 16  # held-out frames evaluated at the end (0 = skip)
    eval_height: int = 0  # novel-view render size at evaluation (0 = the data's)

    _domains = dict(steps=count(), batch_size=count(), devices=count(0), fast_compile=FLAG, lr=LR,
                    weight_decay=number(0.0, 1.0), repeats=seq(count(1, 64), max_len=16), seed=SEED,
                    log_every=count(), ckpt_every=count(), eval_frames=count(0),
                    eval_height=Domain(lambda v: v == 0 or IMAGE_SIDE.check(v) is None,
                                       f"0 (the data's size) or {IMAGE_SIDE.text}"))


@dataclass(frozen=True)
class PretrainRun(Checked):
    """A pretraining run: ``python -m experiments.pretrain`` (its ``config.json``): GEM3D or the ManiGaussian-style
    baseline."""

    preset: str = "tiny"
    method: str = "gem3d"  # 'gem3d' | 'manigaussian'
    workdir: str = "runs/pretrain_tiny"
    model: GEM3DConfig = field(default_factory=GEM3DConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    data: PretrainDataConfig = field(default_factory=PretrainDataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)
    train: PretrainTrainConfig = field(default_factory=PretrainTrainConfig)
    kind: str = "pretrain"  # what config.json records: the kind of run (a policy run says 'policy')

    _domains = dict(preset=text(nonempty=True), method=one_of("gem3d", "manigaussian"), workdir=text(nonempty=True),
                    kind=one_of("pretrain"))
    _cli_root = True  # errors name fields as the command line does ('train.steps')

    def _rules(self) -> None:
        validate(self)


def validate(run: PretrainRun) -> None:
    """The cross-field rules of a pretraining run (ConfigError naming the dotted field; ConfigWarning for settings
    that run but not as meant). Runs whenever a ``PretrainRun`` is built or loaded from a config.json.

    * the collected images hold at least ``fps_sample_num`` pixels per view (FPS draws N of one view's points);
    * ``data.heldout_episodes`` < ``collect.episodes`` (some episodes are left to train on);
    * ``data.fps_pool`` >= the densest ground-truth set (``model.recon.stage_sizes[-1]``);
    * 'manigaussian' renders to learn (``data.num_sup_views`` > 0); ``baseline.chamfer_stage`` is a model stage;
    * warning: ``model.loss.render_delta`` >= ``train.steps`` with supervision views (rendering never starts).
    """
    ext = run.model.extractor if run.method == "gem3d" else run.baseline.extractor
    pixels = run.collect.height * run.collect.width
    if pixels < ext.fps_sample_num:
        raise ConfigError("collect.height", run.collect.height,
                          f"x collect.width={run.collect.width} = {pixels} pixels must be >= the extractor's "
                          f"fps_sample_num={ext.fps_sample_num} (FPS samples N points of one view)")
    if run.data.heldout_episodes >= run.collect.episodes:
        raise ConfigError("data.heldout_episodes", run.data.heldout_episodes,
                          f"must be < collect.episodes={run.collect.episodes} (episodes are left to train on)")
    if run.data.fps_pool < run.model.stage_sizes[-1]:
        raise ConfigError("data.fps_pool", run.data.fps_pool, f"must be >= {run.model.stage_sizes[-1]} points (the "
                                                              "densest ground-truth set)")
    if run.method == "manigaussian" and run.data.num_sup_views == 0:
        raise ConfigError("data.num_sup_views", 0, "must be > 0 for method 'manigaussian' (it trains by rendering)")
    if run.baseline.chamfer_stage > len(run.model.recon.up_factors):
        raise ConfigError("baseline.chamfer_stage", run.baseline.chamfer_stage,
                          f"must be <= {len(run.model.recon.up_factors)} (the model's densest stage)")
    if run.method == "gem3d" and run.data.num_sup_views > 0 and run.model.loss.render_delta >= run.train.steps:
        warnings.warn(f"model.loss.render_delta={run.model.loss.render_delta} >= train.steps={run.train.steps}: "
                      "rendering never starts and the Gaussian head stays untrained (data.num_sup_views 0 makes a "
                      "geometry-only run)", ConfigWarning, stacklevel=2)
