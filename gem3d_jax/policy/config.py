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
from gem3d_jax.config import CollectConfig
from gem3d_jax.geometry.bounds import bounds_array

__all__ = ["PolicyConfig", "PolicyDataConfig", "PolicyTrainConfig", "EvalConfig", "PolicyRun", "DISTILL_MODES",
           "TEACHER_MODES", "FEATURE_NORMS", "DTYPES", "num_rot_bins"]

# 'multi_step' (GEM3D), 'single_step' (the x_t term only), 'none' (PerAct), 'pretrain_finetune' (the pretrained
# extractor as the encoder, fine-tuned): see policy/distill.py
DISTILL_MODES = ("multi_step", "single_step", "none", "pretrain_finetune")
TEACHER_MODES = ("multi_step", "single_step")  # modes whose train step runs a frozen teacher
FEATURE_NORMS = ("none", "layer", "running")  # the action MLP's input normalisation (policy/heads.py)
DTYPES = ("float32", "bfloat16")


def num_rot_bins(rot_res_deg: int) -> int:
    """360 / rot_res_deg; ValueError unless it divides 360 exactly."""
    if isinstance(rot_res_deg, bool) or not isinstance(rot_res_deg, (int, np.integer)) or rot_res_deg <= 0 \
            or 360 % rot_res_deg:
        raise ValueError(f"rot_res_deg must be a positive int dividing 360, got {rot_res_deg!r}")
    return 360 // int(rot_res_deg)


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
    upsample: str = "peract"         # 'peract' (conv k p, trilinear x p, conv k p) | 'transpose' (one ConvTranspose)
    rot_res_deg: int = 5             # PerAct/paper: 5 degrees -> 72 bins per axis
    spatial_softmax_temp: float = 0.01  # PerAct SpatialSoftmax3D temperature
    head_norm: str = "none"          # the action MLP's input features: 'none' (PerAct) | 'layer' | 'running' (heads.py)
    token_norm: bool = False         # LayerNorm on the fresh encoder's patch tokens (PerAct: none)
    pos_init_std: float = 1.0        # std of the learned positional encoding at init (PerAct: 1)
    local_head: bool = False         # the MLP also reads x_t, x_{t+1} and u at the translation target (PerAct: pooled only)
    trans_weight: float = 1.0        # PerAct loss weights: all 1
    rot_weight: float = 1.0
    grip_weight: float = 1.0
    coll_weight: float = 1.0
    # --- distillation
    distill: str = "multi_step"      # 'multi_step' | 'single_step' | 'none' | 'pretrain_finetune'
    teacher_dim: int = 128           # width C_f of the teacher's F (paper: 128)
    lambda_schedule: tuple[float, ...] = (1.0, 0.5, 0.3, 0.2, 0.1, 0.05)  # paper; boundaries not given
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
    # --- numerics
    dtype: str = "float32"           # matmul/conv dtype: 'float32' | 'bfloat16' (params, softmax, losses: float32)

    def __post_init__(self):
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
        """Raises ValueError naming the first bad field."""
        ints = ["D", "patch", "in_channels", "voxel_dim", "proprio_dim", "vocab_size", "max_lang_len", "num_latents",
                "latent_dim", "latent_heads", "latent_dim_head", "cross_heads", "cross_dim_head", "ffn_mult",
                "final_dim", "head_hidden", "rot_res_deg", "teacher_dim", "total_steps", "aug_tries"]
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"PolicyConfig.{name} must be a positive int, got {v!r}")
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f"PolicyConfig.depth must be an int >= 0, got {self.depth!r}")
        if self.D % self.patch:
            raise ValueError(f"PolicyConfig.D={self.D} must be divisible by patch={self.patch}")
        if len(self.bounds) != 6:
            raise ValueError(f"PolicyConfig.bounds must have 6 numbers (x0,y0,z0,x1,y1,z1), got {self.bounds!r}")
        b = self.bounds_array
        if not np.all(np.isfinite(b)) or np.any(b[1] <= b[0]):
            raise ValueError(f"PolicyConfig.bounds must be finite with max > min on each axis, got {self.bounds!r}")
        num_rot_bins(self.rot_res_deg)
        choices = dict(lang_encoder=("learned", "precomputed"), action_head=("discrete", "l2"),
                       upsample=("peract", "transpose"), distill=DISTILL_MODES, dtype=DTYPES,
                       head_norm=FEATURE_NORMS)
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"PolicyConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("input_dropout", "attn_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"PolicyConfig.{name} must be in [0, 1), got {v!r}")
        if not self.lambda_schedule or any(x < 0 for x in self.lambda_schedule):
            raise ValueError(f"PolicyConfig.lambda_schedule must be a non-empty list of weights >= 0, "
                             f"got {self.lambda_schedule!r}")
        if not 0.0 <= self.aug_trans_frac <= 0.5:
            raise ValueError(f"PolicyConfig.aug_trans_frac must be in [0, 0.5], got {self.aug_trans_frac!r}")
        if self.aug_yaw_step_deg <= 0 or self.aug_max_yaw_deg < 0:
            raise ValueError(f"PolicyConfig.aug_max_yaw_deg / aug_yaw_step_deg must be >= 0 / > 0, got "
                             f"{self.aug_max_yaw_deg!r} / {self.aug_yaw_step_deg!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"PolicyConfig.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0.0 <= self.warmup_frac < 1.0:
            raise ValueError(f"PolicyConfig.warmup_frac must be in [0, 1), got {self.warmup_frac!r}")
        if self.trans_label_sigma < 0 or self.rot_label_sigma < 0:
            raise ValueError(f"PolicyConfig.trans_label_sigma / rot_label_sigma must be >= 0, got "
                             f"{self.trans_label_sigma!r} / {self.rot_label_sigma!r}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip_norm < 0:
            raise ValueError(f"PolicyConfig lr > 0, weight_decay >= 0, grad_clip_norm >= 0 required, got "
                             f"{self.lr!r}, {self.weight_decay!r}, {self.grad_clip_norm!r}")

    def replace(self, **kw) -> "PolicyConfig":
        unknown = set(kw) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise KeyError(f"unknown PolicyConfig field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class PolicyDataConfig:
    root: str = "data/policy"  # episodes root: root/<task>/episode_*.npz (front or surround8 rig)
    tasks: tuple[str, ...] = ("meat_on_grill",)
    max_episodes: int = 20  # per task (paper: 20 demos)
    demo_augmentation: bool = True  # PerAct's every-10th-frame chains
    augmentation_every: int = 10
    episode_length: int = 25  # for the proprio time feature (PerAct / GEM3D evaluation: 25)


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation a policy run ends with (``python -m experiments.policy``)."""

    episodes: int = 10  # per task per shift level (paper: 100)
    max_keyframes: int = 25  # paper / PerAct: 25
    shifts: tuple[str, ...] = ("none",)  # 'none' | 'moderate' | 'large'
    seed: int = 1000  # evaluation episodes' env keys (disjoint from collection seeds)
    batch_size: int = 16


@dataclass(frozen=True)
class PolicyTrainConfig:
    steps: int = 3000
    batch_size: int = 1  # per device (paper: 1); the global batch is batch_size x devices
    devices: int = 0  # data-parallel devices; 0 = all visible
    fast_compile: bool = True  # on CPU only: XLA backend optimisation level 0 (compiles ~5x faster)
    seed: int = 0
    log_every: int = 10
    save_fractions: tuple[float, ...] = (0.8, 1.0)  # paper: evaluate the 80% and the final checkpoints


@dataclass(frozen=True)
class PolicyRun:
    """A policy run: ``python -m experiments.policy --task meat_on_grill`` (its ``config.json``)."""

    preset: str = "tiny"
    workdir: str = "runs/policy_tiny"
    teacher: str = ""  # a pretraining run directory ('' = the preset's own, trained first by experiments/ if missing)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: PolicyDataConfig = field(default_factory=PolicyDataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
