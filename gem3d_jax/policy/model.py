"""The GEM3D policy: the full NNX module (paper §3.2, App. A.3; docs/PAPER.md §1.3, §1.9, §2.3).

  observation o_t (front view) --ObservationEncoder--> x_t (T tokens), language, proprio -> sequence (L + T)
  --PerceiverIO (latent dynamics)--> decoder output; its grid part is x_{t+1} (T tokens)
  --PerAct heads--> translation logits over D^3, 3 x 72 rotation bins, gripper (2), collision (2)   [or an L2 vector]
  distillation (train step): one linear map C -> C_f of x_t and x_{t+1}, compared with the frozen teacher's tokens.
  joint 3D branch (``cfg.aux``, train step only): d0 -> Gaussians rendered by splatting (policy/aux_manigaussian.py)
  or a NeRF field rendered by volume quadrature (policy/aux_gnfactor.py), supervised by surround-view images.

Sizes are in :class:`gem3d_jax.policy.config.PolicyConfig`, with the paper's values given field by field; the presets
are built in ``experiments/configs.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from gem3d_jax.policy.config import PolicyConfig
from gem3d_jax.policy.encoder import ExtractorEncoder, ObservationEncoder, VoxelEncoder, proprio_features
from gem3d_jax.policy.heads import L2_DIM, ActionMLP, TranslationHead, pooled_features
from gem3d_jax.policy.language import LearnedLanguageEncoder, PrecomputedTextFeatures, TextFeatureTable
from gem3d_jax.policy.perceiver import PerceiverIO, fan_in_uniform

__all__ = ["PolicyConfig", "PolicyOutputs", "PolicyModel", "count_params"]

@struct.dataclass
class PolicyOutputs:
    """What the policy returns (B = batch, D voxels, T tokens, C token width, C_f teacher width, R rot bins).

    trans (B, D, D, D) float32 translation logits, rot (B, 3, R), grip (B, 2), coll (B, 2) logits (discrete head;
    None with 'l2'); l2 (B, 9) regression [xyz in [-1,1] of the bounds, quat wxyz, grip, coll] (None with 'discrete');
    x_t (B, T, C) encoder tokens; x_next (B, T, C) Perceiver output grid (x_{t+1});
    z_t, z_next (B, T, C_f) their distillation projections (None unless a teacher mode is on);
    z_vox (B, D, D, D, C_f) the translation head's volume u projected for the per-voxel distillation (None unless
    ``cfg.distill_voxels`` > 0);
    d0 (B, D, D, D, C_v) the voxel volume the joint 3D branch reads (None unless ``cfg.aux`` is on).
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
    d0: jax.Array | None = None
    z_vox: jax.Array | None = None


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
                                  moments=cfg.voxel_moments, dtype=dt, rngs=rngs)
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
                                          lang_len=cfg.max_lang_len, pos_init_std=cfg.pos_init_std,
                                          pos_encoding=cfg.pos_encoding, time_features=cfg.time_features,
                                          dtype=dt, rngs=rngs)
        self.perceiver = PerceiverIO(C, cfg.num_latents, cfg.latent_dim, cfg.depth, cfg.latent_heads,
                                     cfg.latent_dim_head, cfg.cross_heads, cfg.cross_dim_head, cfg.ffn_mult,
                                     cfg.input_dropout, cfg.attn_dropout, decoder_residual=cfg.decoder_residual,
                                     dtype=dt, rngs=rngs)
        if cfg.action_head == "discrete":
            self.trans_head = TranslationHead(C, Cv, cfg.final_dim, cfg.patch, cfg.upsample,
                                              token_convs=cfg.token_convs, lang_dim=self._film_dim(cfg),
                                              context=cfg.trans_context, tokens=cfg.trans_tokens, dtype=dt,
                                              conv_impl=cfg.conv_impl, rngs=rngs)
            feat = (4 * Cv + 4 * C + 4 * Cv + (2 * C + Cv if cfg.local_head else 0)
                    + (2 * cfg.rot_crop + 1) ** 3 * Cv * (cfg.rot_crop > 0))
            self.mlp = ActionMLP(feat, cfg.head_hidden, cfg.action_final_dim or cfg.final_dim, 3 * cfg.rot_bins + 4,
                                 norm=cfg.head_norm, dtype=dt, rngs=rngs)
        else:
            self.trans_head = None
            self.mlp = ActionMLP(4 * Cv + 4 * C, cfg.head_hidden, cfg.action_final_dim or cfg.final_dim, L2_DIM, norm=cfg.head_norm, dtype=dt,
                                 rngs=rngs)
        # One linear map C -> C_f for both x_t and x_{t+1} (paper: "a linear map"; sharing is our choice).
        self.distill_proj = (nnx.Linear(C, cfg.teacher_dim, kernel_init=fan_in_uniform, rngs=rngs)
                             if cfg.uses_teacher else None)
        # the per-voxel distillation's 1x1 conv C_v -> C_f on u (ours, off by default: built only when on, so that the
        # parameters of every other run draw the keys they drew before it existed)
        self.voxel_proj = (nnx.Conv(Cv, cfg.teacher_dim, (1, 1, 1), kernel_init=fan_in_uniform, rngs=rngs)
                           if cfg.distill_voxels > 0 else None)
        # the joint 3D branch is built last, so that every other parameter draws the same keys as without it
        self.aux_head = _aux_head(cfg, rngs)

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
        trans = rot = grip = coll = l2 = z_vox = None
        T = cfg.spatial_softmax_temp
        if cfg.action_head == "discrete":
            film = None
            if cfg.lang_film:
                film = enc["lang"]
                if cfg.film_proprio:
                    film = jnp.concatenate([film.astype(jnp.float32), proprio_features(proprio, cfg.time_features)],
                                           axis=-1)
            trans, u = self.trans_head(x_grid, d0, film)
            if self.voxel_proj is not None:
                z_vox = self.voxel_proj(u.astype(jnp.float32))
            feats = pooled_features([d0, x_grid, u], T)
            if cfg.local_head or cfg.rot_crop:
                idx = self._target_voxel(trans, trans_idx)
                if cfg.local_head:
                    feats = jnp.concatenate([feats, self._local_features(idx, enc["x_t"], x_next, u)], -1)
                if cfg.rot_crop:
                    feats = jnp.concatenate([feats, self._crop_features(idx, d0)], -1)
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
                             z_t=z_t, z_next=z_next, d0=d0 if self.aux_head is not None else None, z_vox=z_vox)

    @staticmethod
    def _film_dim(cfg: PolicyConfig) -> int:
        """Width of the translation head's FiLM vector: the pooled instruction (C) [+ proprio]; 0 without FiLM."""
        proprio = cfg.proprio_dim + 2 * cfg.time_features
        return (cfg.token_dim + (proprio if cfg.film_proprio else 0)) if cfg.lang_film else 0

    def _target_voxel(self, trans, trans_idx) -> jax.Array:
        """The translation target (B, 3) int32 where the local features are read: ``trans_idx`` (training: the label
        voxel, teacher forcing) or the heatmap's arg-max (inference; no gradient flows through the choice)."""
        b, D = trans.shape[0], self.cfg.D
        if trans_idx is None:
            flat = jnp.argmax(jax.lax.stop_gradient(trans).reshape(b, -1), axis=-1)
            trans_idx = jnp.stack([flat // (D * D), (flat // D) % D, flat % D], axis=-1)
        return jnp.clip(trans_idx.astype(jnp.int32), 0, D - 1)

    def _crop_features(self, idx, d0) -> jax.Array:
        """d0's (2r+1)^3 voxels centred on idx (B, 3) (zeros past the grid's faces), flattened -> (B, (2r+1)^3 C_v)
        float32 (``PolicyConfig.rot_crop`` = r). Unlike the pooled features it keeps where in the neighbourhood each
        occupied voxel lies: a lever's direction across the 3-4 voxels it fills (benchmarks/yaw_readability.py)."""
        r = self.cfg.rot_crop
        k = 2 * r + 1
        pad = jnp.pad(d0.astype(jnp.float32), ((0, 0), (r, r), (r, r), (r, r), (0, 0)))
        crop = jax.vmap(lambda v, i: jax.lax.dynamic_slice(v, (i[0], i[1], i[2], 0), (k, k, k, v.shape[-1])))(pad, idx)
        return crop.reshape(crop.shape[0], -1)

    def _local_features(self, idx, x_t, x_next, u) -> jax.Array:
        """[x_t token, x_{t+1} token, u voxel] at the translation target idx (B, 3) -> (B, 2 C + C_v) float32."""
        cfg = self.cfg
        g = idx // cfg.patch
        tok = (g[:, 0] * cfg.grid + g[:, 1]) * cfg.grid + g[:, 2]  # C-order token index (ObservationEncoder)
        pick = jax.vmap(lambda x, i: x[i])
        u_at = jax.vmap(lambda v, i: v[i[0], i[1], i[2]])(u, idx)
        return jnp.concatenate([pick(x_t, tok), pick(x_next, tok), u_at], -1).astype(jnp.float32)


def _aux_head(cfg: PolicyConfig, rngs: nnx.Rngs):
    """The joint 3D branch of ``cfg.aux`` (None for 'none')."""
    if cfg.aux == "manigaussian":
        from gem3d_jax.policy.aux_manigaussian import ManiGaussianAux

        return ManiGaussianAux(cfg, rngs=rngs)
    if cfg.aux == "gnfactor":
        from gem3d_jax.policy.aux_gnfactor import GNFactorAux

        return GNFactorAux(cfg, rngs=rngs)
    return None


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
