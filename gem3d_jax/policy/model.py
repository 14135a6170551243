"""The GEM3D policy: configuration and the full NNX module (paper §3.2, App. A.3; docs/PAPER.md §1.3, §1.9, §2.3).

  observation o_t (front view) --ObservationEncoder--> x_t (T tokens), language, proprio -> sequence (L + T)
  --PerceiverIO (latent dynamics)--> decoder output; its grid part is x_{t+1} (T tokens)
  --PerAct heads--> translation logits over D^3, 3 x 72 rotation bins, gripper (2), collision (2)   [or an L2 vector]
  distillation (train step): one linear map C -> C_f of x_t and x_{t+1}, compared with the frozen teacher's tokens.

Sizes are in :class:`PolicyConfig`, with the paper's values given field by field; presets ``tiny`` (tests, CPU),
``default`` (one GPU, minutes) and ``paper``.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from envs import workspace
from gem3d_jax import geometry as geo
from gem3d_jax.policy.distill import DISTILL_MODES, TEACHER_MODES
from gem3d_jax.policy.encoder import ExtractorEncoder, ObservationEncoder, VoxelEncoder
from gem3d_jax.policy.heads import FEATURE_NORMS, L2_DIM, ActionMLP, TranslationHead, pooled_features
from gem3d_jax.policy.labels import num_rot_bins
from gem3d_jax.policy.language import LearnedLanguageEncoder, PrecomputedTextFeatures, TextFeatureTable
from gem3d_jax.policy.perceiver import PerceiverIO, fan_in_uniform

__all__ = ["PolicyConfig", "PolicyOutputs", "PolicyModel", "count_params"]

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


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
        return geo.bounds_array(self.bounds)

    @property
    def compute_dtype(self):
        return _DTYPES[self.dtype]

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
                       upsample=("peract", "transpose"), distill=DISTILL_MODES, dtype=tuple(_DTYPES),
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

    # ----------------------------------------------------------------- (de)serialisation, presets
    def replace(self, **kw) -> "PolicyConfig":
        unknown = set(kw) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise KeyError(f"unknown PolicyConfig field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise KeyError(f"unknown PolicyConfig field(s) {sorted(unknown)}")
        d = dict(d)
        for k in ("bounds", "lambda_schedule"):
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        return cls(**d)

    @classmethod
    def tiny(cls, **kw) -> "PolicyConfig":
        """CPU tests: D=16, p=4 -> 64 tokens (4^3), 32 latents x 64, depth 1, no dropout."""
        base = dict(D=16, patch=4, voxel_dim=16, max_lang_len=8, num_latents=32, latent_dim=64, depth=1,
                    latent_heads=2, latent_dim_head=32, cross_dim_head=32, final_dim=16, head_hidden=64,
                    input_dropout=0.0, attn_dropout=0.0, total_steps=100)
        base.update(kw)
        return cls(**base)

    @classmethod
    def default(cls, **kw) -> "PolicyConfig":
        """One GPU, minutes: D=48, p=4 -> 1728 tokens (12^3), 256 latents x 256, depth 4, 4 x 64 heads."""
        base = dict(total_steps=3000)
        base.update(kw)
        return cls(**base)

    @classmethod
    def paper(cls, **kw) -> "PolicyConfig":
        """The paper's sizes: D=100, p=5 -> 8000 tokens + 77 language, 2048 latents x 512, depth 6, 8 x 64."""
        base = dict(D=100, patch=5, max_lang_len=77, num_latents=2048, latent_dim=512, depth=6, latent_heads=8,
                    latent_dim_head=64, total_steps=12000)
        base.update(kw)
        return cls(**base)


@struct.dataclass
class PolicyOutputs:
    """What the policy returns (B = batch, D voxels, T tokens, C token width, C_f teacher width, R rot bins).

    trans (B, D, D, D) float32 translation logits, rot (B, 3, R), grip (B, 2), coll (B, 2) logits (discrete head;
    None with 'l2'); l2 (B, 9) regression [xyz in [-1,1] of the bounds, quat wxyz, grip, coll] (None with 'discrete');
    x_t (B, T, C) encoder tokens; x_next (B, T, C) Perceiver output grid (x_{t+1});
    z_t, z_next (B, T, C_f) their distillation projections (None unless a teacher mode is on).
    """

    trans: jax.Array | None
    rot: jax.Array | None
    grip: jax.Array | None
    coll: jax.Array | None
    l2: jax.Array | None
    x_t: jax.Array
    x_next: jax.Array
    z_t: jax.Array | None
    z_next: jax.Array | None


class PolicyModel(nnx.Module):
    """The full policy. ``PolicyModel(cfg, rngs=nnx.Rngs(seed), text_features=None, extractor=None)``.

    text_features: a :class:`TextFeatureTable` (required iff ``cfg.lang_encoder == 'precomputed'``).
    extractor: the pretrained ``Extractor3D`` (required iff ``cfg.distill == 'pretrain_finetune'``; its parameters
      become policy parameters and are fine-tuned; its volume must be (D, D, D, teacher_dim)).

    Call (batched): rgb (B,H,W,3) float [0,1], points (B,H,W,3) world metres, valid (B,H,W) bool, proprio (B,4),
    lang_ids (B,L) int32, lang_mask (B,L) bool, key (dropout; None = deterministic) -> :class:`PolicyOutputs`.
    """

    def __init__(self, cfg: PolicyConfig, *, rngs: nnx.Rngs, text_features: TextFeatureTable | None = None,
                 extractor: nnx.Module | None = None):
        if not isinstance(cfg, PolicyConfig):
            raise ValueError(f"cfg must be a PolicyConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        dt = cfg.compute_dtype
        C, Cv = cfg.token_dim, cfg.voxel_dim
        if cfg.distill == "pretrain_finetune":
            if extractor is None:
                raise ValueError("distill='pretrain_finetune' needs the pretrained extractor (extractor=...)")
            volume = ExtractorEncoder(extractor, cfg.D, cfg.patch, cfg.teacher_dim, Cv, dtype=dt, rngs=rngs)
        else:
            if extractor is not None:
                raise ValueError(f"extractor is only used with distill='pretrain_finetune', not {cfg.distill!r}")
            volume = VoxelEncoder(cfg.D, cfg.patch, cfg.bounds_array, Cv, cfg.in_channels, token_norm=cfg.token_norm,
                                  dtype=dt, rngs=rngs)
        if cfg.lang_encoder == "precomputed":
            if text_features is None:
                raise ValueError("lang_encoder='precomputed' needs text_features (language.load_text_features)")
            if text_features.ids.shape[1] != cfg.max_lang_len:
                raise ValueError(f"text features have length {text_features.ids.shape[1]}, "
                                 f"cfg.max_lang_len is {cfg.max_lang_len}")
            language = PrecomputedTextFeatures(text_features, C, rngs=rngs)
        else:
            language = LearnedLanguageEncoder(cfg.vocab_size, cfg.max_lang_len, C, rngs=rngs)
        self.encoder = ObservationEncoder(volume, language, grid=cfg.grid, voxel_dim=Cv, proprio_dim=cfg.proprio_dim,
                                          lang_len=cfg.max_lang_len, pos_init_std=cfg.pos_init_std, dtype=dt,
                                          rngs=rngs)
        self.perceiver = PerceiverIO(C, cfg.num_latents, cfg.latent_dim, cfg.depth, cfg.latent_heads,
                                     cfg.latent_dim_head, cfg.cross_heads, cfg.cross_dim_head, cfg.ffn_mult,
                                     cfg.input_dropout, cfg.attn_dropout, dtype=dt, rngs=rngs)
        if cfg.action_head == "discrete":
            self.trans_head = TranslationHead(C, Cv, cfg.final_dim, cfg.patch, cfg.upsample, dtype=dt, rngs=rngs)
            feat = 4 * Cv + 4 * C + 4 * Cv + (2 * C + Cv if cfg.local_head else 0)
            self.mlp = ActionMLP(feat, cfg.head_hidden, cfg.final_dim, 3 * cfg.rot_bins + 4,
                                 norm=cfg.head_norm, dtype=dt, rngs=rngs)
        else:
            self.trans_head = None
            self.mlp = ActionMLP(4 * Cv + 4 * C, cfg.head_hidden, cfg.final_dim, L2_DIM, norm=cfg.head_norm, dtype=dt,
                                 rngs=rngs)
        # One linear map C -> C_f for both x_t and x_{t+1} (paper: "a linear map"; sharing is our choice).
        self.distill_proj = (nnx.Linear(C, cfg.teacher_dim, kernel_init=fan_in_uniform, rngs=rngs)
                             if cfg.uses_teacher else None)

    def __call__(self, rgb, points, valid, proprio, lang_ids, lang_mask, *, key: jax.Array | None = None,
                 trans_idx: jax.Array | None = None, update_stats: bool = False) -> PolicyOutputs:
        """trans_idx (B, 3) int: where the ``local_head`` reads its features (training: the label voxel, as teacher
        forcing); None = the arg-max of the model's own heatmap (inference). update_stats: merge this batch into the
        running feature statistics (``head_norm='running'``; the train step sets it, inference does not)."""
        cfg = self.cfg
        _check_inputs(cfg, rgb, points, valid, proprio, lang_ids, lang_mask)
        enc = self.encoder(rgb, points, valid, proprio, lang_ids, lang_mask)
        out, _ = self.perceiver(enc["seq"], enc["seq_mask"], key=key)
        b = out.shape[0]
        x_next = out[:, cfg.max_lang_len:]  # crop the language positions out (PerAct)
        x_grid = x_next.reshape(b, cfg.grid, cfg.grid, cfg.grid, x_next.shape[-1])
        d0 = enc["d0"]
        trans = rot = grip = coll = l2 = None
        T = cfg.spatial_softmax_temp
        if cfg.action_head == "discrete":
            trans, u = self.trans_head(x_grid, d0)
            feats = pooled_features([d0, x_grid, u], T)
            if cfg.local_head:
                feats = jnp.concatenate([feats, self._local_features(trans, trans_idx, enc["x_t"], x_next, u)], -1)
            o = self.mlp(feats, update_stats)
            R = cfg.rot_bins
            rot = o[:, : 3 * R].reshape(b, 3, R)
            grip = o[:, 3 * R: 3 * R + 2]
            coll = o[:, 3 * R + 2: 3 * R + 4]
        else:
            l2 = self.mlp(pooled_features([d0, x_grid], T), update_stats)
        z_t = z_next = None
        if self.distill_proj is not None:
            z_t = self.distill_proj(enc["x_t"].astype(jnp.float32))
            z_next = self.distill_proj(x_next.astype(jnp.float32))
        return PolicyOutputs(trans=trans, rot=rot, grip=grip, coll=coll, l2=l2, x_t=enc["x_t"], x_next=x_next,
                             z_t=z_t, z_next=z_next)


    def _local_features(self, trans, trans_idx, x_t, x_next, u) -> jax.Array:
        """[x_t token, x_{t+1} token, u voxel] at the translation target -> (B, 2 C + C_v) float32. The target is
        ``trans_idx`` or the heatmap's arg-max (no gradient flows through the choice)."""
        cfg = self.cfg
        b, D = trans.shape[0], cfg.D
        if trans_idx is None:
            flat = jnp.argmax(jax.lax.stop_gradient(trans).reshape(b, -1), axis=-1)
            trans_idx = jnp.stack([flat // (D * D), (flat // D) % D, flat % D], axis=-1)
        idx = jnp.clip(trans_idx.astype(jnp.int32), 0, D - 1)
        g = idx // cfg.patch
        tok = (g[:, 0] * cfg.grid + g[:, 1]) * cfg.grid + g[:, 2]  # C-order token index (ObservationEncoder)
        pick = jax.vmap(lambda x, i: x[i])
        u_at = jax.vmap(lambda v, i: v[i[0], i[1], i[2]])(u, idx)
        return jnp.concatenate([pick(x_t, tok), pick(x_next, tok), u_at], -1).astype(jnp.float32)


def _check_inputs(cfg: PolicyConfig, rgb, points, valid, proprio, lang_ids, lang_mask) -> None:
    """Shape checks at trace time (ValueError naming the array)."""
    if points.ndim != 4 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, H, W, 3), got {tuple(points.shape)}")
    bhw = points.shape[:3]
    if rgb.shape != bhw + (3,):
        raise ValueError(f"rgb must be {bhw + (3,)} like points, got {tuple(rgb.shape)}")
    if valid.shape != bhw:
        raise ValueError(f"valid must be {bhw}, got {tuple(valid.shape)}")
    if proprio.shape != (bhw[0], cfg.proprio_dim):
        raise ValueError(f"proprio must be {(bhw[0], cfg.proprio_dim)}, got {tuple(proprio.shape)}")
    if lang_ids.shape != (bhw[0], cfg.max_lang_len) or lang_mask.shape != lang_ids.shape:
        raise ValueError(f"lang_ids and lang_mask must be {(bhw[0], cfg.max_lang_len)}, got "
                         f"{tuple(lang_ids.shape)} and {tuple(lang_mask.shape)}")
    if not jnp.issubdtype(lang_ids.dtype, jnp.integer):
        raise ValueError(f"lang_ids must be integer token ids, got dtype {lang_ids.dtype}")


def count_params(model: nnx.Module) -> int:
    """Number of trainable scalars (nnx.Param leaves) of a module (works on nnx.eval_shape'd modules too)."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
