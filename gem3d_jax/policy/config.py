"""Configuration of the policy and of a policy run (``python -m experiments.policy``): sizes, train step, data,
training loop and evaluation. Frozen dataclasses; the paper's / PerAct's value is given field by field where it
exists, and every field the paper leaves open says what we chose. The presets (tiny / small / default / paper) are
built in ``experiments/configs.py`` from these classes; ``config.json`` beside every run is ``gem3d_jax.config.to_dict``
of a :class:`PolicyRun`. This module imports no jax (``--help`` and config.json reads stay fast).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from envs import workspace
from envs.tasks import LOADABLE as _TASKS
from gem3d_jax.config import (BOUNDS, FLAG, LR, SEED, Checked, CollectConfig, Domain, check_domains, count, number,
                              one_of, seq, text)
from gem3d_jax.errors import ConfigError, ConfigWarning
from gem3d_jax.geometry.bounds import bounds_array

__all__ = ["PolicyConfig", "PolicyDataConfig", "PolicyTrainConfig", "EvalConfig", "PolicyRun", "DISTILL_MODES",
           "TEACHER_MODES", "AUX_MODES", "FEATURE_NORMS", "DTYPES", "SHIFT_NAMES", "num_rot_bins", "validate"]

# 'multi_step' (GEM3D), 'single_step' (the x_t term only), 'none' (PerAct), 'pretrain_finetune' (the pretrained
# extractor as the encoder, fine-tuned): see policy/distill.py
DISTILL_MODES = ("multi_step", "single_step", "none", "pretrain_finetune")
TEACHER_MODES = ("multi_step", "single_step")  # modes whose train step runs a frozen teacher
FEATURE_NORMS = ("none", "layer", "running")  # the action MLP's input normalisation (policy/heads.py)
DTYPES = ("float32", "bfloat16")
# The joint auxiliary 3D branch trained with the policy (issue 18): 'none' (PerAct / GEM3D), 'manigaussian'
# (policy/aux_manigaussian.py: Gaussians regressed from d0 + the dynamics branch), 'gnfactor' (policy/aux_gnfactor.py:
# a NeRF MLP on trilinear samples of d0). Both need surround views in the demonstrations.
AUX_MODES = ("none", "manigaussian", "gnfactor")


def num_rot_bins(rot_res_deg: int) -> int:
    """360 / rot_res_deg; ConfigError (a ValueError) unless it divides 360 exactly."""
    if isinstance(rot_res_deg, bool) or not isinstance(rot_res_deg, (int, np.integer)) or rot_res_deg <= 0 \
            or 360 % rot_res_deg:
        raise ConfigError("rot_res_deg", rot_res_deg, "must be a positive int dividing 360")
    return 360 // int(rot_res_deg)


ROT_RES = Domain(lambda v: num_rot_bins(v) > 0, "a positive int dividing 360 (degrees per rotation bin)")
SHIFT_NAMES = ("none", "moderate", "large")  # envs.cameras.SHIFT_LEVELS (which imports jax; a test keeps them equal)
FRACTION = number(0.0, 1.0, hi_open=True)
WEIGHT = number(0.0)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Every size and switch of the policy and its train step. Paper / PerAct values in the comments.

    Derived (properties): ``grid`` = D / patch, ``num_tokens`` = grid^3, ``token_dim`` = 2 voxel_dim,
    ``rot_bins`` = 360 / rot_res_deg, ``seq_len`` = max_lang_len + num_tokens, ``bounds_array`` (2, 3).
    """

    # --- voxel grid and token grid
    D: int = 48                      # paper: 100 (pretrain and policy share it)
    patch: int = 4                   # paper: 5 (100/5 = 20, 20^3 = 8000 tokens)
    bounds: tuple[float, ...] = workspace.SCENE_BOUNDS  # (x0,y0,z0,x1,y1,z1); paper: RLBench's box (docs/PAPER.md §1.2; ours: docs/CONTRACTS.md §2)
    in_channels: int = 10            # PerAct's occupancy channels
    voxel_dim: int = 64              # PerAct im_channels 64; token width = 2 x this (patch feats ++ proprio)
    proprio_dim: int = 4             # [gripper_open, finger_l, finger_r, time] (PerAct LOW_DIM_SIZE)
    # --- language
    vocab_size: int = 64             # set from Tokenizer.vocab_size (paper: CLIP RN50, 77 tokens x 512)
    max_lang_len: int = 16           # paper/PerAct: 77
    lang_encoder: str = "learned"    # 'learned' | 'precomputed' (features from a .npz; the CLIP slot)
    # --- PerceiverIO
    num_latents: int = 256           # paper: 2048
    latent_dim: int = 256            # paper: 512
    depth: int = 4                   # paper: 6 self-attention layers
    latent_heads: int = 4            # paper: 8
    latent_dim_head: int = 64        # paper: 64
    cross_heads: int = 1             # PerAct: 1
    cross_dim_head: int = 64         # PerAct: 64
    ffn_mult: int = 4                # PerAct: GEGLU, mult 4
    input_dropout: float = 0.1       # PerAct: 0.1 (encoder cross-attention weights)
    attn_dropout: float = 0.1        # PerAct: 0.1 (self-attention weights)
    # --- heads
    action_head: str = "discrete"    # 'discrete' (PerAct CE heads) | 'l2' (paper's formula)
    final_dim: int = 64              # PerAct final_dim 64
    head_hidden: int = 256           # PerAct dense0 width 256
    action_final_dim: int = 0        # width of the rotation / gripper / collision MLP's last hidden layer (ours;
                                     # 0: final_dim, as PerAct, which shares one width with the translation volume);
                                     # 3 x 72 + 4 logits come out of it, a rank-8 map at the tiny final_dim 8
    upsample: str = "peract"         # 'peract' (conv k p, trilinear x p, conv k p) | 'transpose' (one ConvTranspose) |
                                     # 'conv_transpose' (conv k 3 on the token grid, then the ConvTranspose)
    token_convs: int = 0             # residual Conv3D k3 blocks on x_{t+1}'s token grid before the translation
                                     # upsampling (ours; PerAct: 0; heads.py)
    lang_film: bool = False          # FiLM of the translation head's full-resolution input by the pooled instruction
                                     # (ours; PerAct: off): lets a per-voxel feature pick the named object (heads.py)
    trans_context: int = 0           # residual dilated (1, 2, 4, ..) Conv3D k3 blocks on the head's full-resolution
                                     # volume u before its logits (ours; PerAct: 0; heads.py)
    trans_tokens: bool = True        # the translation head reads the upsampled x_{t+1} grid (PerAct); False: d0 alone
                                     # (a local head; ours; needs lang_film; heads.py). With False, distillation
                                     # reaches the translation only through d0's 1x1 conv (heads.py says why)
    film_proprio: bool = False       # FiLM's conditioning vector is [pooled instruction, proprio] (ours; needs
                                     # lang_film): the local head's only cue for the keyframe's stage
    time_features: int = 0           # sin/cos pairs of pi 2^j t (j < n) appended to the proprio's time t (ours;
                                     # PerAct: 0, t alone): consecutive keyframes differ by 2 / 24 in t, and the
                                     # pre-grasp and the grasp, which share their xy, differ in nothing else
    rot_res_deg: int = 5             # PerAct/paper: 5 degrees -> 72 bins per axis
    spatial_softmax_temp: float = 0.01  # PerAct SpatialSoftmax3D temperature
    head_norm: str = "none"          # the action MLP's input features: 'none' (PerAct) | 'layer' | 'running' (heads.py)
    token_norm: bool = False         # LayerNorm on the fresh encoder's patch tokens (PerAct: none)
    voxel_moments: bool = False      # + 6 input channels: the points' spread inside each voxel (PerAct: none; a thin
                                     # bar's direction within a voxel, geometry.point_moments). Measured (tiny,
                                     # turn_tap, 128x128, 3,000 steps): yaw fit 16% against 22% without; off
    pos_init_std: float = 1.0        # std of the learned positional encoding at init (PerAct: 1)
    pos_encoding: str = "learned"    # 'learned' (PerAct) | 'fourier' (+ fixed 3D Fourier features of the token centres)
    decoder_residual: bool = False   # Perceiver IO's decoder query residual: x_{t+1} = tokens + cross-attn (PerAct: off)
    local_head: bool = False         # the MLP also reads x_t, x_{t+1} and u at the translation target (PerAct: pooled only)
    rot_crop: int = 0                # r > 0: the MLP also reads d0's (2r+1)^3 voxels around the translation target,
                                     # flattened (ours; PerAct: pooled only): the grasped part's local shape, e.g. a
                                     # lever's direction, which the pooled features blur (model.py). Measured
                                     # (tiny, turn_tap, 128x128, 3,000 steps, r = 2): yaw fit 10% against 22%; off
    trans_weight: float = 1.0        # PerAct loss weights: all 1
    rot_weight: float = 1.0
    grip_weight: float = 1.0
    coll_weight: float = 1.0
    # --- distillation
    distill: str = "multi_step"      # 'multi_step' | 'single_step' | 'none' | 'pretrain_finetune'
    teacher_dim: int = 128           # width C_f of the teacher's F (paper: 128)
    lambda_schedule: tuple[float, ...] = (1.0, 0.5, 0.3, 0.2, 0.1, 0.05)  # paper; boundaries not given
    distill_voxels: float = 0.0      # weight of a per-voxel term (ours; paper: none): the translation head's volume
                                     # u, through a 1x1 conv to C_f, towards the teacher's full-resolution F of o_t;
                                     # the route by which the teacher reaches a local head (trans_tokens=False);
                                     # inactive without a teacher mode: set to 0 there (the presets set it for
                                     # GEM3D; a PerAct run of the same preset only turns distill off)
    # --- optimisation
    total_steps: int = 12000         # paper: 12K per task (sets the lambda boundaries)
    lr: float = 1e-4                 # paper: 1e-4 AdamW
    weight_decay: float = 0.01       # paper: not given; PyTorch AdamW's default
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    grad_clip_norm: float = 0.0      # 0 = off (paper: not given; PerAct: none)
    lr_schedule: str = "constant"    # 'constant' (paper / PerAct) | 'cosine' (linear warm-up, cosine decay to 0)
    warmup_frac: float = 0.0         # warm-up length as a fraction of total_steps (cosine schedule)
    # --- labels (0 = PerAct's one-hot targets)
    trans_label_sigma: float = 0.0   # Gaussian label smoothing of the translation heatmap target, in voxels
    rot_label_sigma: float = 0.0     # Gaussian (circular) label smoothing of the rotation bins, in bins
    # --- SE(3) augmentation inside the step (PerAct: aug_xyz 0.125, aug_rpy [0, 0, 45], 5-degree steps)
    augment: bool = True
    aug_trans_frac: float = 0.125
    aug_max_yaw_deg: float = 45.0
    aug_yaw_step_deg: float = 5.0
    aug_tries: int = 10              # PerAct: 10 retries, else the unperturbed sample
    # --- joint auxiliary 3D branch (GNFactor / ManiGaussian baselines; 'none' = today's policy, nothing added)
    aux: str = "none"                # 'none' | 'manigaussian' | 'gnfactor'
    aux_weight: float = 0.01         # L = L_action + aux_weight * L_aux (GNFactor / ManiGaussian lambda_nerf 0.01)
    aux_hidden: int = 512            # ResNetFC width (both official: 512)
    aux_blocks: int = 5              # ResNetFC blocks (official: 5)
    aux_combine_layer: int = 3       # blocks the d0 latent is added into (official: 3)
    aux_pe_freqs: int = 6            # positional encoding of box-normalised xyz (official: 6 octaves, factor 1.5)
    aux_pe_factor: float = 1.5
    aux_splat_backend: str = "auto"  # ManiGaussian: gem3d_jax.splat backend ('auto' | 'tiled' | 'pallas' | 'dense')
    aux_tile_capacity: int = 1024    # ManiGaussian: Gaussians per 16 x 16 tile list
    mg_dyna_weight: float = 0.1      # ManiGaussian lambda_dyna (0.1: the official geo+sem+dyna script; yaml 0.01)
    mg_dyna_warmup_frac: float = 0.03  # dynamics loss on from this fraction of total_steps (official 3000 / 100010)
    mg_scale_max: float = 0.05       # ManiGaussian: scale = min(exp(raw), 0.05) metres
    nerf_rays: int = 512             # GNFactor: rays per sample per step, from one random view (official 512)
    nerf_coarse: int = 64            # stratified samples per ray (official 64)
    nerf_fine: int = 32              # fine samples per ray, of which nerf_fine_depth near the coarse depth (32 / 16)
    nerf_fine_depth: int = 16
    nerf_near: float = 0.1           # ray sampling range, metres along the ray (official z_near 0.1, z_far 4.0)
    nerf_far: float = 4.0
    # --- numerics
    dtype: str = "float32"           # matmul/conv dtype: 'float32' | 'bfloat16' (params, softmax, losses: float32)
    conv_impl: str = "auto"          # the translation head's 3D convs (nn.layers.conv3d_same): 'auto' (shifted
                                     # matmuls on CPU; elsewhere XLA's conv, dilated ones on interleaved sub-grids)
                                     # | 'lax' | 'shift' | 's2b'; one function by any path (a resumed run may change it)

    # The domain of every field (gem3d_jax.config): angles in degrees within [0, 180], widths and counts >= 1.
    _domains = dict(
        D=count(4, 160), patch=count(1, 16), bounds=BOUNDS, in_channels=one_of(10), voxel_dim=count(),
        proprio_dim=one_of(4), vocab_size=count(), max_lang_len=count(1, 256),
        lang_encoder=one_of("learned", "precomputed"), num_latents=count(), latent_dim=count(), depth=count(0),
        latent_heads=count(), latent_dim_head=count(), cross_heads=count(), cross_dim_head=count(), ffn_mult=count(),
        input_dropout=FRACTION, attn_dropout=FRACTION, action_head=one_of("discrete", "l2"), final_dim=count(),
        action_final_dim=count(0), head_hidden=count(), upsample=one_of("peract", "transpose", "conv_transpose"), token_convs=count(0, 16),
        lang_film=FLAG, trans_context=count(0, 6), trans_tokens=FLAG, film_proprio=FLAG, time_features=count(0, 8), rot_res_deg=ROT_RES,
        spatial_softmax_temp=number(0.0, lo_open=True), head_norm=one_of(*FEATURE_NORMS), token_norm=FLAG, voxel_moments=FLAG,
        pos_init_std=number(0.0), pos_encoding=one_of("learned", "fourier"), decoder_residual=FLAG, local_head=FLAG,
        rot_crop=count(0, 8),
        trans_weight=WEIGHT, rot_weight=WEIGHT, grip_weight=WEIGHT, coll_weight=WEIGHT,
        distill=one_of(*DISTILL_MODES), teacher_dim=count(), distill_voxels=WEIGHT, lambda_schedule=seq(WEIGHT),
        total_steps=count(), lr=LR,
        weight_decay=number(0.0, 1.0), b1=FRACTION, b2=FRACTION, eps=number(0.0, 1.0, lo_open=True),
        grad_clip_norm=WEIGHT, lr_schedule=one_of("constant", "cosine"), warmup_frac=FRACTION,
        trans_label_sigma=WEIGHT, rot_label_sigma=WEIGHT, augment=FLAG, aug_trans_frac=number(0.0, 0.5),
        aug_max_yaw_deg=number(0.0, 180.0), aug_yaw_step_deg=number(0.0, 180.0, lo_open=True), aug_tries=count(),
        aux=one_of(*AUX_MODES), aux_weight=WEIGHT, aux_hidden=count(), aux_blocks=count(), aux_combine_layer=count(0),
        aux_pe_freqs=count(0, 16), aux_pe_factor=number(0.0, lo_open=True),
        aux_splat_backend=one_of("auto", "tiled", "pallas", "dense"), aux_tile_capacity=count(1, 1 << 20),
        mg_dyna_weight=WEIGHT, mg_dyna_warmup_frac=FRACTION, mg_scale_max=number(0.0, 1.0, lo_open=True),
        nerf_rays=count(), nerf_coarse=count(2), nerf_fine=count(0), nerf_fine_depth=count(0),
        nerf_near=number(0.0, lo_open=True), nerf_far=number(0.0, lo_open=True),
        dtype=one_of(*DTYPES), conv_impl=one_of("auto", "lax", "shift", "s2b"))

    def __post_init__(self):
        if self.distill_voxels and self.distill not in TEACHER_MODES:
            # inactive without a teacher: stored as 0, as it acts (a PerAct run of a preset that sets it for GEM3D)
            object.__setattr__(self, "distill_voxels", 0.0)
        self.validate()

    # ----------------------------------------------------------------- derived
    @property
    def grid(self) -> int:
        return self.D // self.patch

    @property
    def num_tokens(self) -> int:
        return self.grid ** 3

    @property
    def token_dim(self) -> int:
        return 2 * self.voxel_dim

    @property
    def rot_bins(self) -> int:
        return num_rot_bins(self.rot_res_deg)

    @property
    def seq_len(self) -> int:
        return self.max_lang_len + self.num_tokens

    @property
    def bounds_array(self) -> np.ndarray:
        return bounds_array(self.bounds)

    @property
    def compute_dtype(self):
        import jax.numpy as jnp  # here, not at module level: this module imports no jax

        return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[self.dtype]

    @property
    def uses_teacher(self) -> bool:
        """True for the modes whose train step runs a frozen teacher (multi_step, single_step)."""
        return self.distill in TEACHER_MODES

    # ----------------------------------------------------------------- checks
    def validate(self) -> None:
        """Raises ConfigError (a ValueError) naming the first field outside its domain (``_domains``) or breaking a
        rule between fields."""
        check_domains(self)
        if self.D % self.patch:
            raise ConfigError("PolicyConfig.D", self.D, f"must be divisible by patch={self.patch}")
        if self.augment and 0 < self.aug_max_yaw_deg < self.aug_yaw_step_deg:
            raise ConfigError("PolicyConfig.aug_yaw_step_deg", self.aug_yaw_step_deg,
                              f"must be <= aug_max_yaw_deg={self.aug_max_yaw_deg} (else no yaw is ever drawn)")
        for name, on in (("film_proprio", self.film_proprio), ("trans_tokens", not self.trans_tokens)):
            if on and not self.lang_film:
                raise ConfigError(f"PolicyConfig.{name}", getattr(self, name),
                                  "needs lang_film=True (the FiLM that carries the instruction and proprio)")
        if self.distill_voxels > 0 and self.uses_teacher and self.action_head != "discrete":
            raise ConfigError("PolicyConfig.distill_voxels", self.distill_voxels,
                              f"needs action_head='discrete' (it distils the translation head's volume); "
                              f"action_head={self.action_head!r}")
        if not self.trans_tokens and self.token_convs:
            raise ConfigError("PolicyConfig.token_convs", self.token_convs,
                              "must be 0 with trans_tokens=False (the head does not read the token grid)")
        if self.trans_label_sigma > self.D:
            raise ConfigError("PolicyConfig.trans_label_sigma", self.trans_label_sigma,
                              f"must be <= D={self.D} voxels (a wider target is flat)")
        if self.nerf_fine_depth > self.nerf_fine:
            raise ConfigError("PolicyConfig.nerf_fine_depth", self.nerf_fine_depth,
                              f"must be <= nerf_fine={self.nerf_fine} (they are part of the fine samples)")
        if self.nerf_far <= self.nerf_near:
            raise ConfigError("PolicyConfig.nerf_far", self.nerf_far, f"must be > nerf_near={self.nerf_near}")
        if self.rot_label_sigma > self.rot_bins:
            raise ConfigError("PolicyConfig.rot_label_sigma", self.rot_label_sigma,
                              f"must be <= the {self.rot_bins} rotation bins (a wider target is flat)")

    def replace(self, **kw) -> "PolicyConfig":
        unknown = set(kw) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise KeyError(f"unknown PolicyConfig field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class PolicyDataConfig(Checked):
    root: str = "data/policy"  # episodes root: root/<task>/episode_*.npz (front or surround8 rig)
    tasks: tuple[str, ...] = ("meat_on_grill",)
    max_episodes: int = 20  # per task (paper: 20 demos)
    demo_augmentation: bool = True  # PerAct's every-10th-frame chains
    augmentation_every: int = 10
    episode_length: int = 25  # for the proprio time feature (PerAct / GEM3D evaluation: 25)

    _domains = dict(root=text(nonempty=True), tasks=seq(one_of(*_TASKS)), max_episodes=count(),
                    demo_augmentation=FLAG, augmentation_every=count(), episode_length=count(2))


@dataclass(frozen=True)
class EvalConfig(Checked):
    """Closed-loop evaluation a policy run ends with (``python -m experiments.policy``)."""

    episodes: int = 10  # per task per shift level (paper: 100)
    max_keyframes: int = 25  # paper / PerAct: 25
    shifts: tuple[str, ...] = ("none",)  # 'none' | 'moderate' | 'large'
    seed: int = 1000  # evaluation episodes' env keys (disjoint from collection seeds)
    batch_size: int = 16

    _domains = dict(episodes=count(0), max_keyframes=count(1, 100), shifts=seq(one_of(*SHIFT_NAMES)), seed=SEED,
                    batch_size=count())  # episodes 0 = no evaluation at the end of training


@dataclass(frozen=True)
class PolicyTrainConfig(Checked):
    steps: int = 3000
    batch_size: int = 1  # per device (paper: 1); the global batch is batch_size x devices
    devices: int = 0  # data-parallel devices; 0 = all visible
    # on CPU only: XLA optimisation level 0 (faster compiles, slower steps). Off: the tiny policy's 300 steps trained
    # in 146 s at level 0 against 84 s at XLA's default (2 cores, back to back, 2026-12-23)
    fast_compile: bool = False
    seed: int = 0
    log_every: int = 10
    save_fractions: tuple[float, ...] = (0.8, 1.0)  # paper: evaluate the 80% and the final checkpoints

    _domains = dict(steps=count(), batch_size=count(), devices=count(0), fast_compile=FLAG, seed=SEED,
                    log_every=count(), save_fractions=seq(number(0.0, 1.0, lo_open=True)))


@dataclass(frozen=True)
class PolicyRun(Checked):
    """A policy run: ``python -m experiments.policy --task meat_on_grill`` (its ``config.json``)."""

    preset: str = "tiny"
    workdir: str = "runs/policy_tiny"
    teacher: str = ""  # a pretraining run directory ('' = the preset's own, trained first by experiments/ if missing)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: PolicyDataConfig = field(default_factory=PolicyDataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    kind: str = "policy"  # what config.json records: the kind of run (a pretraining run says 'pretrain')

    _domains = dict(preset=text(nonempty=True), workdir=text(nonempty=True), teacher=text(), kind=one_of("policy"))
    _cli_root = True  # errors name fields as the command line does ('train.steps')

    def _rules(self) -> None:
        validate(self)


def validate(run: PolicyRun, teacher=None) -> None:
    """The cross-field rules of a policy run (ConfigError naming the dotted field; ConfigWarning for settings that run
    but not as meant). Runs whenever a ``PolicyRun`` is built or loaded; with ``teacher`` (the teacher's
    ``PretrainRun``, read from ``run.teacher``) also the teacher's rules.

    * warning: ``policy.total_steps`` != ``train.steps``: the distillation weights (and a cosine lr) follow
      total_steps, not the steps trained;
    * with a teacher: its extractor's D, bounds and feature width equal the policy's D, bounds and teacher_dim, and
      the policy's images hold at least its ``fps_sample_num`` pixels.
    """
    import warnings

    if run.policy.total_steps != run.train.steps:
        warnings.warn(f"policy.total_steps={run.policy.total_steps} != train.steps={run.train.steps}: the "
                      f"distillation weights (and a cosine lr) are scheduled over {run.policy.total_steps} steps",
                      ConfigWarning, stacklevel=2)
    if teacher is None:
        return
    ext = teacher.model.extractor if teacher.method == "gem3d" else teacher.baseline.extractor
    where = f" (teacher {run.teacher})"
    if ext.D != run.policy.D:
        raise ConfigError("policy.D", run.policy.D, f"must equal the teacher's D={ext.D}{where}")
    if not np.allclose(np.asarray(ext.bounds, np.float64), np.asarray(run.policy.bounds, np.float64), atol=1e-6):
        raise ConfigError("policy.bounds", list(run.policy.bounds), f"must equal the teacher's bounds "
                                                                     f"{list(ext.bounds)}{where}")
    if ext.feat_dim != run.policy.teacher_dim:
        raise ConfigError("policy.teacher_dim", run.policy.teacher_dim,
                          f"must equal the teacher's feature width feat_dim={ext.feat_dim}{where}")
    pixels = run.collect.height * run.collect.width
    if pixels < ext.fps_sample_num:
        raise ConfigError("collect.height", run.collect.height,
                          f"x collect.width={run.collect.width} = {pixels} pixels must be >= the teacher's "
                          f"fps_sample_num={ext.fps_sample_num}{where}")
