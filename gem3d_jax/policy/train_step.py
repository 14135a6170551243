"""The policy's loss and jitted train step (paper §3.2, App. A.3; PerAct's SE(3) augmentation, docs/PAPER.md §2.6).

One step, all inside ``jax.jit`` (one compile):
  1. key = fold_in(key, state.step); split into augmentation and dropout keys.
  2. SE(3) augmentation per sample (vmapped): ``aug_tries`` (yaw, shift) draws at once (yaw a multiple of 5 degrees in
     [-45, 45] about the vertical axis through the keyframe gripper position, shift +-12.5% of the bounds per axis);
     the first draw whose augmented target position stays inside the bounds is used, else the identity. The same
     transform moves o_t's points, o_{t+1}'s points and the target pose; the labels are recomputed from the new pose.
  3. Teacher (modes 'multi_step' / 'single_step'): the frozen extractor on the same augmented o_t (and o_{t+1}),
     F -> patchify_mean -> reference tokens, under stop_gradient; its state is a separate, non-optimised argument.
  4. Policy forward; loss = w_t CE(trans) + w_r sum_axes CE(rot) + w_g CE(grip) + w_c CE(coll)
     (or the L2 regression) + lambda(step) * (L_distill + distill_voxels * L_vox) [+ aux_weight * L_aux: the
     joint 3D branch (``cfg.aux``, GNFactor / ManiGaussian) renders d0 into the surround views, whose cameras move
     with the augmentation]. L_vox (ours, off by default): the mean over voxels of 1 - cos(1x1 conv of the
     translation head's volume u, the teacher's F of o_t).
  5. AdamW (optax), built from the config by :func:`make_optimizer`.

Parallelism: the step is a pure function of (TrainState, batch, key[, teacher_state]); every per-sample operation is
vmapped and the loss is a batch mean, so the batch axis can be sharded over a 1-D ('data',) mesh with
``NamedSharding`` (state replicated), and ``step.pure`` can be ``jax.vmap``-ped over a leading seed axis of
(TrainState, key).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.flatten_util import ravel_pytree

from gem3d_jax import geometry as geo
from gem3d_jax.policy import labels as lab
from gem3d_jax.policy.distill import cosine_distance, distill_lambda, distill_terms, teacher_tokens
from gem3d_jax.policy.config import PolicyConfig
from gem3d_jax.policy.model import PolicyOutputs
from gem3d_jax.trainer import TrainState

__all__ = ["BATCH_KEYS", "TrainState", "make_optimizer", "init_train_state", "augment_batch", "compute_loss",
           "make_train_step", "validate_batch", "check_teacher_config"]

# key -> (shape with symbolic B, H, W, L; dtype kind). The lead's data pipeline produces exactly these.
BATCH_KEYS: dict[str, tuple[tuple[str, ...], str]] = {
    "rgb": (("B", "H", "W", 3), "float"),          # o_t front view, float32 in [0, 1]
    "points": (("B", "H", "W", 3), "float"),       # o_t world points (metres) per pixel, from depth + K + cam2world
    "valid": (("B", "H", "W"), "bool"),            # depth > 0 (the crop to the bounds happens inside)
    "next_rgb": (("B", "H", "W", 3), "float"),     # o_{t+1}: the next keyframe's observation (teacher input only)
    "next_points": (("B", "H", "W", 3), "float"),
    "next_valid": (("B", "H", "W"), "bool"),
    "proprio": (("B", "P"), "float"),              # P = 4: [gripper_open, finger_l, finger_r, time]
    "lang_ids": (("B", "L"), "int"),               # Tokenizer.encode ids, int32
    "lang_mask": (("B", "L"), "bool"),
    "action_pos": (("B", 3), "float"),             # target keyframe gripper position, world metres
    "action_quat": (("B", 4), "float"),            # target orientation, unit quaternion wxyz
    "action_grip": (("B",), "any"),                # gripper open after the keyframe (bool or 0/1)
    "action_coll": (("B",), "any"),                # ignore collisions (bool or 0/1)
}
# The joint 3D branch's supervision (cfg.aux != 'none'; V surround views of o_t, and of o_{t+1} for ManiGaussian's
# dynamics): rgb float32 in [0, 1], the cameras' intrinsics and poses in the world (before augmentation).
AUX_BATCH_KEYS: dict[str, tuple[tuple[str, ...], str]] = {
    "sup_rgb": (("B", "V", "Hs", "Ws", 3), "float"),
    "sup_K": (("B", "V", 3, 3), "float"),
    "sup_cam2world": (("B", "V", 4, 4), "float"),
    "next_sup_rgb": (("B", "V", "Hs", "Ws", 3), "float"),
}


def lr_schedule(cfg: PolicyConfig):
    """The learning rate as a function of the step: constant ``cfg.lr`` (the paper, PerAct), or a linear warm-up over
    ``warmup_frac`` of ``total_steps`` followed by a cosine decay to 0 at ``total_steps``."""
    if cfg.lr_schedule == "constant":
        return optax.constant_schedule(cfg.lr)
    warm = int(round(cfg.warmup_frac * cfg.total_steps))
    return optax.warmup_cosine_decay_schedule(0.0 if warm else cfg.lr, cfg.lr, warm, max(cfg.total_steps, warm + 1),
                                              end_value=0.0)


def make_optimizer(cfg: PolicyConfig) -> optax.GradientTransformation:
    """AdamW(lr schedule, b1, b2, eps, weight_decay) from the config, after optional global-norm clipping."""
    # a constant lr stays a float: optax then keeps no schedule count, and older checkpoints' opt_state still fits
    lr = cfg.lr if cfg.lr_schedule == "constant" else lr_schedule(cfg)
    tx = optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
    if cfg.grad_clip_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip_norm), tx)
    return tx


def init_train_state(model: nnx.Module, cfg: PolicyConfig) -> tuple[nnx.GraphDef, TrainState]:
    """Splits a PolicyModel into (graphdef, TrainState(step=0, params, rest, opt_state))."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    opt_state = make_optimizer(cfg).init(ravel_pytree(params)[0])
    return graphdef, TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=opt_state)


def check_teacher_config(teacher_cfg: Any, cfg: PolicyConfig) -> None:
    """The teacher and the policy must share D and the bounds, and the teacher's width must be ``teacher_dim``
    (ValueError otherwise). ``teacher_cfg``: any object with ``D``, ``bounds`` ((2, 3) or 6 numbers) and optionally
    ``feat_dim`` attributes, e.g. ``pretrain.model.Extractor3DConfig``."""
    D = getattr(teacher_cfg, "D", None)
    if D != cfg.D:
        raise ValueError(f"teacher D={D} differs from the policy's D={cfg.D}")
    fd = getattr(teacher_cfg, "feat_dim", None)
    if fd is not None and fd != cfg.teacher_dim:
        raise ValueError(f"teacher feat_dim={fd} differs from the policy's teacher_dim={cfg.teacher_dim}")
    try:
        tb = np.asarray(geo.flat_bounds(getattr(teacher_cfg, "bounds", None)), np.float64)
    except (TypeError, ValueError):
        tb = np.full(6, np.nan)
    if not np.allclose(tb, np.asarray(geo.flat_bounds(cfg.bounds), np.float64), atol=1e-6):
        raise ValueError(f"teacher bounds {tb.tolist()} differ from the policy's {list(cfg.bounds)}")


def validate_batch(batch: Mapping[str, Any], cfg: PolicyConfig, *, need_next: bool | None = None) -> None:
    """Host-side check of a batch (numpy/jax arrays): keys, shapes, dtypes, NaN/Inf. Raises KeyError / ValueError.

    ``need_next`` (default: cfg.uses_teacher) requires the next_* keys.
    """
    need_next = (cfg.uses_teacher and "teacher_tokens" not in batch) if need_next is None else need_next
    sizes: dict[str, int] = {"L": cfg.max_lang_len, "P": cfg.proprio_dim}
    keys = dict(BATCH_KEYS)
    if cfg.aux != "none":
        keys.update(AUX_BATCH_KEYS if cfg.aux == "manigaussian" else
                    {k: v for k, v in AUX_BATCH_KEYS.items() if not k.startswith("next_")})
    for name, (shape, kind) in keys.items():
        if name not in batch:
            if name.startswith("next_") and not need_next and name not in AUX_BATCH_KEYS:
                continue
            if name in AUX_BATCH_KEYS:
                raise KeyError(f"batch is missing {name!r}: aux={cfg.aux!r} needs the surround views of a surround8 "
                               "collection (python -m experiments.collect --views surround8)")
            raise KeyError(f"batch is missing {name!r} (needs {sorted(BATCH_KEYS)})")
        a = np.asarray(batch[name])
        if a.ndim != len(shape):
            raise ValueError(f"batch[{name!r}] must have shape {shape}, got {a.shape}")
        for sym, n in zip(shape, a.shape):
            if isinstance(sym, int):
                if n != sym:
                    raise ValueError(f"batch[{name!r}] must have shape {shape}, got {a.shape}")
            elif sizes.setdefault(sym, n) != n:
                raise ValueError(f"batch[{name!r}] has {sym}={n}, other arrays have {sym}={sizes[sym]}")
        if kind == "int" and not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"batch[{name!r}] must be integer, got {a.dtype}")
        if kind == "float" and not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(f"batch[{name!r}] contains NaN or Inf (first at index {bad})")


# ---------------------------------------------------------------------------------------------- augmentation
def _augment_one(key: jax.Array, s: dict, cfg: PolicyConfig, with_next: bool) -> tuple[dict, jax.Array]:
    bnd = jnp.asarray(cfg.bounds_array)
    keys = jax.random.split(key, cfg.aug_tries)
    yaw, shift = jax.vmap(lambda k: geo.sample_yaw_translation(k, bnd, cfg.aug_trans_frac, cfg.aug_max_yaw_deg,
                                                               cfg.aug_yaw_step_deg))(keys)
    pos, quat = s["action_pos"].astype(jnp.float32), s["action_quat"].astype(jnp.float32)
    pos_n, _ = jax.vmap(lambda y, t: geo.augment_pose(pos, quat, y, t, pos))(yaw, shift)
    ok_n = geo.in_bounds(pos_n, bnd)  # (tries,)
    first = jnp.argmax(ok_n)
    ok = jnp.any(ok_n)
    yaw = jnp.where(ok, yaw[first], jnp.zeros_like(yaw[first]))
    shift = jnp.where(ok, shift[first], jnp.zeros_like(shift[first]))
    out = dict(s)
    pos2, quat2 = geo.augment_pose(pos, quat, yaw, shift, pos)
    # the fallback is the exact identity (not a rotation by 0 about the pivot, which rounds)
    out["action_pos"], out["action_quat"] = jnp.where(ok, pos2, pos), jnp.where(ok, quat2, quat)
    names = ["points", "next_points"] if with_next else ["points"]
    for name in names:
        p = s[name].astype(jnp.float32)
        moved = geo.augment_points(p.reshape(-1, 3), yaw, shift, pos).reshape(p.shape)
        out[name] = jnp.where(ok, moved, p)
    return out, dict(ok=ok, yaw=yaw, shift=shift, pivot=pos)


def augment_batch(batch: Mapping[str, jax.Array], key: jax.Array, cfg: PolicyConfig,
                  with_next: bool | None = None) -> tuple[dict, dict]:
    """SE(3) augmentation of a batch (see the module docstring). Only points, next_points, action_pos and action_quat
    change; each sample gets p' = Rz(yaw) (p - pivot) + pivot + shift (``geometry.augment_points``).

    Returns (batch', aug) with aug = dict(ok (B,) bool: a draw was kept (False: the identity was used), yaw (B,)
    radians, shift (B, 3) metres, pivot (B, 3) = the original target position); ``geometry.augmentation_matrix``
    turns them into 4x4 world transforms (e.g. to move cameras along), ``geometry.inverse_augmentation`` undoes them.
    """
    with_next = ("next_points" in batch) if with_next is None else with_next
    names = ["points", "action_pos", "action_quat"] + (["next_points"] if with_next else [])
    sub = {k: batch[k] for k in names}
    b = batch["points"].shape[0]
    new, aug = jax.vmap(lambda k, s: _augment_one(k, s, cfg, with_next))(jax.random.split(key, b), sub)
    out = dict(batch)
    out.update(new)
    return out, aug


# ---------------------------------------------------------------------------------------------- loss
def _ce(logits: jax.Array, label: jax.Array) -> jax.Array:
    """Cross entropy per sample: logits (..., K), integer label (...,) -> (...,) float32."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    return -jnp.take_along_axis(logp, label[..., None].astype(jnp.int32), axis=-1)[..., 0]


def _gauss_weights(d2: jax.Array, sigma: float) -> jax.Array:
    """Normalised Gaussian weights exp(-d^2 / 2 sigma^2) over the last axis (d2: squared distances in cells)."""
    w = jnp.exp(-0.5 * d2 / (sigma * sigma))
    return w / jnp.sum(w, axis=-1, keepdims=True)


def trans_soft_ce(logits: jax.Array, idx: jax.Array, sigma: float) -> jax.Array:
    """CE of the translation heatmap against a Gaussian label of width ``sigma`` voxels around the label voxel.

    logits (B, D, D, D), idx (B, 3) int -> (B,). The target is separable, so it is built per axis (3 x D numbers)
    and the D^3 product only appears inside the weighted sum of log-probabilities. sigma = 0: the one-hot CE.
    """
    b, D = logits.shape[0], logits.shape[-1]
    flat = logits.reshape(b, -1).astype(jnp.float32)
    if sigma <= 0:
        return _ce(flat, geo.flat_voxel_index(idx, D))
    g = jnp.arange(D, dtype=jnp.float32)
    w = _gauss_weights((g[None, None, :] - idx[..., None].astype(jnp.float32)) ** 2, sigma)  # (B, 3, D)
    logp = jax.nn.log_softmax(flat, axis=-1).reshape(b, D, D, D)
    return -jnp.einsum("bijk,bi,bj,bk->b", logp, w[:, 0], w[:, 1], w[:, 2])


def rot_soft_ce(logits: jax.Array, bins: jax.Array, sigma: float) -> jax.Array:
    """CE of each rotation axis against a circular Gaussian label of width ``sigma`` bins. logits (B, 3, R),
    bins (B, 3) int -> (B, 3). sigma = 0: the one-hot CE."""
    if sigma <= 0:
        return _ce(logits, bins)
    R = logits.shape[-1]
    d = jnp.abs(jnp.arange(R)[None, None, :] - bins[..., None]) % R
    d = jnp.minimum(d, R - d).astype(jnp.float32)
    w = _gauss_weights(d * d, sigma)
    return -jnp.sum(w * jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1), axis=-1)


def _action_terms(out: PolicyOutputs, labels: lab.ActionLabels, batch: Mapping, cfg: PolicyConfig) -> dict:
    b = labels.grip.shape[0]
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    R = cfg.rot_bins
    if cfg.action_head == "discrete":
        trans_flat = out.trans.reshape(b, -1)
        t_idx = lab.flat_voxel_index(labels.trans_idx, cfg.D)
        ce_trans = _ce(trans_flat, t_idx)  # one-hot CE: p(label) below, and the loss when sigma = 0
        ce_rot = _ce(out.rot, labels.rot_bins)  # (B, 3)
        loss_trans = jnp.mean(trans_soft_ce(out.trans, labels.trans_idx, cfg.trans_label_sigma)
                              if cfg.trans_label_sigma > 0 else ce_trans)
        loss_rot = jnp.mean(jnp.sum(rot_soft_ce(out.rot, labels.rot_bins, cfg.rot_label_sigma)
                                    if cfg.rot_label_sigma > 0 else ce_rot, axis=-1))
        loss_grip = jnp.mean(_ce(out.grip, labels.grip))
        loss_coll = jnp.mean(_ce(out.coll, labels.coll))
        pred = lab.logits_to_labels(out)
        action = (cfg.trans_weight * loss_trans + cfg.rot_weight * loss_rot + cfg.grip_weight * loss_grip
                  + cfg.coll_weight * loss_coll)
        # the probability each head gives its label (diagnostics: how far the D^3-way heatmap is from its prior 1/D^3)
        terms = dict(loss_trans=loss_trans, loss_rot=loss_rot, loss_grip=loss_grip, loss_coll=loss_coll,
                     p_trans=jnp.mean(jnp.exp(-ce_trans)), p_rot=jnp.mean(jnp.exp(-ce_rot)))
    else:
        target = lab.encode_l2_target(batch["action_pos"], batch["action_quat"], batch["action_grip"],
                                      batch["action_coll"], cfg.bounds_array)
        err = (out.l2 - target) ** 2
        terms = dict(loss_trans=jnp.mean(jnp.sum(err[:, :3], -1)), loss_rot=jnp.mean(jnp.sum(err[:, 3:7], -1)),
                     loss_grip=jnp.mean(err[:, 7]), loss_coll=jnp.mean(err[:, 8]))
        action = (cfg.trans_weight * terms["loss_trans"] + cfg.rot_weight * terms["loss_rot"]
                  + cfg.grip_weight * terms["loss_grip"] + cfg.coll_weight * terms["loss_coll"])
        p_pos, p_quat, p_grip, p_coll = lab.decode_l2(out.l2, cfg.bounds_array)
        pred = lab.encode_action(p_pos, p_quat, p_grip, p_coll, cfg.bounds_array, cfg.D, cfg.rot_res_deg)
    vox_err = jnp.max(jnp.abs(pred.trans_idx - labels.trans_idx), axis=-1)
    rot_err = jnp.max(lab.rot_bin_distance(pred.rot_bins, labels.rot_bins, R), axis=-1)
    terms.update(
        loss_action=action,
        acc_trans=jnp.mean(f32(vox_err == 0)),
        acc_trans_1vox=jnp.mean(f32(vox_err <= 1)),
        acc_rot=jnp.mean(f32(rot_err <= 1)),
        acc_grip=jnp.mean(f32(pred.grip == labels.grip)),
        acc_coll=jnp.mean(f32(pred.coll == labels.coll)),
    )
    return terms


def compute_loss(params, rest, teacher_state, batch: Mapping[str, jax.Array], key: jax.Array, step: jax.Array, *,
                 graphdef: nnx.GraphDef, teacher_graphdef: nnx.GraphDef | None,
                 cfg: PolicyConfig) -> tuple[jax.Array, tuple[dict, Any]]:
    """The scalar training loss and (metrics, updated rest state). Differentiate w.r.t. ``params`` only.

    teacher_state / teacher_graphdef: the frozen teacher (None in modes 'none' / 'pretrain_finetune').
    """
    if cfg.distill_voxels > 0 and "teacher_tokens" in batch:
        raise ValueError("distill_voxels needs the teacher's full-resolution F; cached teacher tokens do not have it")
    key_aug, key_drop = jax.random.split(key)
    with_next = cfg.distill == "multi_step"
    if cfg.augment:
        batch, aug = augment_batch(batch, key_aug, cfg, with_next=with_next)
        aug_ok = aug["ok"]
    else:
        aug_ok = jnp.ones((batch["points"].shape[0],), bool)
    labels = lab.encode_action(batch["action_pos"], batch["action_quat"], batch["action_grip"], batch["action_coll"],
                               cfg.bounds_array, cfg.D, cfg.rot_res_deg)
    model = nnx.merge(graphdef, params, rest, copy=True)  # copy: fresh Variables of this trace (running stats mutate)
    use_dropout = cfg.input_dropout > 0 or cfg.attn_dropout > 0
    out = model(batch["rgb"], batch["points"], batch["valid"], batch["proprio"], batch["lang_ids"],
                batch["lang_mask"], key=key_drop if use_dropout else None,
                trans_idx=labels.trans_idx if (cfg.local_head or cfg.rot_crop) else None, update_stats=True)
    _, _, new_rest = nnx.split(model, nnx.Param, ...)
    metrics = _action_terms(out, labels, batch, cfg)
    lam = distill_lambda(step, cfg.total_steps, cfg.lambda_schedule)
    zero = jnp.zeros((), jnp.float32)
    dist = dict(distill_t=zero, distill_next=zero, distill=zero)
    vox = zero
    if cfg.uses_teacher:
        if teacher_graphdef is None or teacher_state is None:
            raise ValueError(f"distill={cfg.distill!r} needs a teacher (graphdef, state)")
        b = batch["rgb"].shape[0]
        if "teacher_tokens" in batch:  # cached per frame (no augmentation): the teacher need not run
            if cfg.augment:
                raise ValueError("cached teacher tokens are only valid without SE(3) augmentation")
            parts = [batch["teacher_tokens"]] + ([batch["next_teacher_tokens"]] if with_next else [])
            ref = jax.lax.stop_gradient(jnp.concatenate(parts, axis=0).astype(jnp.float32))
        else:
            teacher = nnx.merge(teacher_graphdef, jax.lax.stop_gradient(teacher_state))
            if with_next:
                rgb = jnp.concatenate([batch["rgb"], batch["next_rgb"]], axis=0)
                pts = jnp.concatenate([batch["points"], batch["next_points"]], axis=0)
                val = jnp.concatenate([batch["valid"], batch["next_valid"]], axis=0)
            else:
                rgb, pts, val = batch["rgb"], batch["points"], batch["valid"]
            F, _ = teacher(rgb, pts, val)
            if F.shape[1:] != (cfg.D,) * 3 + (cfg.teacher_dim,):
                raise ValueError(f"teacher volume is {tuple(F.shape[1:])}, the policy expects "
                                 f"{(cfg.D,) * 3 + (cfg.teacher_dim,)} (PolicyConfig.D / teacher_dim)")
            ref = jax.lax.stop_gradient(teacher_tokens(F.astype(jnp.float32), cfg.patch))
            if cfg.distill_voxels > 0:
                # every voxel counts, empty ones too: the teacher's F says where the scene is not as well
                vox = jnp.mean(cosine_distance(out.z_vox, jax.lax.stop_gradient(F[:b].astype(jnp.float32))))
        if with_next:
            dist = distill_terms(out.z_t, ref[:b], out.z_next, ref[b:])
        else:
            dist = distill_terms(out.z_t, ref)
    dist["distill_vox"] = vox
    loss = metrics["loss_action"] + lam * (dist["distill"] + cfg.distill_voxels * vox)
    if cfg.aux != "none":
        b = batch["rgb"].shape[0]
        if cfg.augment:  # the surround cameras move with the scene (T @ cam2world)
            aug_T = jax.vmap(geo.augmentation_matrix)(aug["yaw"], aug["shift"], aug["pivot"])
            aug_T = jnp.where(aug["ok"][:, None, None], aug_T, jnp.eye(4, dtype=jnp.float32))
        else:
            aug_T = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (b, 4, 4))
        # a key of its own (folded in, not split off): the augmentation and dropout draws stay those of PerAct
        aux = model.aux_head.loss(out.d0, batch, aug_T, jax.random.fold_in(key, 0x3D), step)
        loss = loss + cfg.aux_weight * aux["aux"]
        metrics.update(aux)
    metrics.update(dist, loss=loss, distill_lambda=lam, aug_ok=jnp.mean(aug_ok.astype(jnp.float32)))
    return loss, (metrics, new_rest)


def module_grad_norms(grads) -> dict:
    """Gradient norm per module of the policy: each top-level module (``gnorm/perceiver``, ``gnorm/trans_head``, ...)
    and each part of the encoder (``gnorm/encoder.volume``, ``gnorm/encoder.pos``, ...)."""
    out = {}
    for name, sub in grads.items():
        out[f"gnorm/{name}"] = optax.global_norm(sub)
        if name == "encoder" and hasattr(sub, "items"):
            out.update({f"gnorm/encoder.{k}": optax.global_norm(v) for k, v in sub.items()})
    return out


# ---------------------------------------------------------------------------------------------- step factory
def make_train_step(graphdef: nnx.GraphDef, cfg: PolicyConfig,
                    teacher: tuple[nnx.GraphDef, Any] | None = None, *, donate: bool = True) -> Callable:
    """Builds ``step(train_state, batch, key) -> (train_state, metrics)``, compiled once with ``jax.jit``.

    graphdef: from :func:`init_train_state`. teacher: ``(teacher_graphdef, teacher_state)`` from
    ``nnx.split(extractor)`` (put it in eval mode first if it has dropout/batch norm), required iff
    ``cfg.uses_teacher``. The teacher state is passed to the compiled function as an argument that is neither
    optimised nor donated (so it is not baked into the program as a constant and never enters the optimiser).

    batch: dict of arrays with the keys of ``BATCH_KEYS`` (shapes there; next_* only needed for 'multi_step').
    key: a jax.random key; the step folds in ``train_state.step`` itself, so one base key may be passed every step.
    metrics: dict of float32 scalars: loss, loss_action, loss_trans, loss_rot (sum of the 3 axes), loss_grip,
      loss_coll, distill_t, distill_next, distill (before lambda), distill_vox (L_vox, 0 when off), distill_lambda,
      acc_trans (argmax == label), acc_trans_1vox (within 1 voxel per axis), acc_rot (all 3 bins within +-1,
      circular), acc_grip, acc_coll, aug_ok (fraction of samples whose augmentation draw was kept), grad_norm,
      param_norm, update_norm, lr.

    The returned function carries ``step.jitted(train_state, batch, key, teacher_state)`` (for AOT lowering or
    explicit shardings), ``step.pure`` (the same, not jitted: ``jax.vmap`` it over a seed axis), ``step.teacher_state``
    and ``step.trace_count()`` (how often it was traced).
    """
    if cfg.uses_teacher and teacher is None:
        raise ValueError(f"distill={cfg.distill!r} needs teacher=(graphdef, state); use distill='none' without one")
    if not cfg.uses_teacher and teacher is not None:
        raise ValueError(f"distill={cfg.distill!r} runs no teacher; pass teacher=None")
    t_graphdef, t_state = teacher if teacher is not None else (None, None)
    tx = make_optimizer(cfg)
    traces = [0]

    def pure(ts: TrainState, batch, key, teacher_state):
        traces[0] += 1
        key = jax.random.fold_in(key, ts.step)
        grad_fn = jax.value_and_grad(compute_loss, has_aux=True)
        (_, (metrics, new_rest)), grads = grad_fn(ts.params, ts.rest, teacher_state, batch, key, ts.step,
                                                  graphdef=graphdef, teacher_graphdef=t_graphdef, cfg=cfg)
        p_flat, unravel = ravel_pytree(ts.params)
        g_flat, _ = ravel_pytree(grads)
        updates, opt_state = tx.update(g_flat, ts.opt_state, p_flat)
        p_flat = optax.apply_updates(p_flat, updates)
        params = unravel(p_flat)
        metrics.update(grad_norm=optax.global_norm(g_flat), param_norm=optax.global_norm(p_flat),
                       update_norm=optax.global_norm(updates),
                       lr=jnp.asarray(lr_schedule(cfg)(ts.step), jnp.float32))
        metrics.update(module_grad_norms(grads))
        return TrainState(step=ts.step + 1, params=params, rest=new_rest, opt_state=opt_state), metrics

    jitted = jax.jit(pure, donate_argnums=(0,) if donate else ())

    def step(ts: TrainState, batch, key):
        return jitted(ts, batch, key, t_state)

    step.jitted = jitted
    step.pure = pure
    step.teacher_state = t_state
    step.trace_count = lambda: traces[0]
    return step
