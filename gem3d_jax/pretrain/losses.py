"""Pretraining losses (paper §3.1, App. A.3), view-selection helpers, schedules and functional train steps.

The batch dict (what the data pipeline hands to ``pretrain_loss``; arrays with a leading scene axis B):

    rgb            (B, H, W, 3) float32 in [0, 1]   the single input view
    points         (B, H, W, 3) float32 world m     its back-projected pixels (may be SE(3)-augmented)
    valid          (B, H, W)    bool               depth hit (depth > 0)
    gt_points_i    (B, n_i, 3)  float32 world m     FPS subset of the fused multi-view GT cloud, i = 0..3,
                                                    n_i = cfg.stage_sizes[i] (e.g. 343, 686, 1372, 5488)
    gt_mask_i      (B, n_i)     bool               valid rows of gt_points_i (fewer GT points -> padded)
    sup_rgb        (B, V, Hs, Ws, 3) float32 [0, 1] supervision views (needed only when rendering)
    sup_K          (B, V, 3, 3) float32            their intrinsics (OpenCV, pixels)
    sup_cam2world  (B, V, 4, 4) float32            their poses (OpenCV camera -> world)
    sup_mask       (B, V)       bool               which views to use in this step
    sup_pixel_mask (B, V, Hs, Ws) bool, optional   pixels that count (e.g. those whose GT point lies inside the
                                                    bounds); absent = every pixel

The renderer is an argument: ``render_fn(gaussians, rig, height, width, background) -> obj with .rgb``, called
once for the whole batch (Gaussians (B, N, ...), rig (B, V, ...) -> rgb (B, V, H, W, 3)), e.g.
``functools.partial(gem3d_jax.splat.render, backend='auto', tile_capacity=...)``; ``vmap_render`` adapts a
single-scene renderer (the tests pass a small dense stand-in).
"""

from __future__ import annotations

import types
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from gem3d_jax.trainer import TrainState  # noqa: F401  (the one TrainState; re-exported)
from gem3d_jax.geometry.camera import Rig
from gem3d_jax import geometry as geo
from gem3d_jax.metrics import mean_psnr, ssim

__all__ = [
    "chamfer_loss",
    "focal_photometric_loss",
    "mse",
    "render_views",
    "vmap_render",
    "pretrain_loss",
    "validate_batch",
    "supervision_view_mask",
    "select_views",
    "render_enabled",
    "repeats_at",
    "TrainState",
    "init_train_state",
    "make_train_step",
]

RenderFn = Callable[..., Any]


# ---------------------------------------------------------------------------------------------------------------
# Geometry loss


def chamfer_loss(
    pred_points_list, gt_points_list, gt_masks, *, pred_masks=None, weights: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Sum over point sets of the squared Chamfer-L2 (GEM3D Eq. 1 = SnowflakeNet ``cd_l2``), mean over scenes.

    pred_points_list: sequence of (B, n_i, 3) world metres (seeds + SPD outputs); gt_points_list: the same number
    of (B, m_i, 3) GT subsets (m_i = n_i normally); gt_masks: (B, m_i) bool each; pred_masks: None or (B, n_i)
    bool each. weights: (B,) float per-scene weights (e.g. 0 for empty scenes) or None (all 1).
    Returns (total loss () m^2, per-set values (num_sets,) m^2), both weighted means over scenes.
    Identical clouds give exactly 0.
    """
    if not (len(pred_points_list) == len(gt_points_list) == len(gt_masks)):
        raise ValueError(f"{len(pred_points_list)} predicted sets, {len(gt_points_list)} GT sets, "
                         f"{len(gt_masks)} masks: they must match")
    b = pred_points_list[0].shape[0]
    w = jnp.ones((b,), jnp.float32) if weights is None else weights.astype(jnp.float32)
    per = []
    for i, (p, g, m) in enumerate(zip(pred_points_list, gt_points_list, gt_masks)):
        pm = jnp.ones(p.shape[:2], bool) if pred_masks is None else pred_masks[i]
        cd = jax.vmap(geo.chamfer_l2)(p, g, pm, m)  # (B,)
        per.append(jnp.sum(w * cd) / jnp.maximum(jnp.sum(w), 1.0))
    per = jnp.stack(per)
    return jnp.sum(per), per


# ---------------------------------------------------------------------------------------------------------------
# Photometric losses and metrics


def _pixel_mask(shape, mask):
    """Broadcasts a (..., H, W) pixel mask or a (...,) image mask to the (..., H, W, 1) float weights of images of
    shape (..., H, W, 3)."""
    if mask is None:
        return jnp.ones(shape[:-1] + (1,), jnp.float32)
    m = mask.astype(jnp.float32)
    while m.ndim < len(shape) - 1:
        m = m[..., None]
    return jnp.broadcast_to(m, shape[:-1])[..., None]


def focal_photometric_loss(pred: jax.Array, target: jax.Array, gamma: float, mask: jax.Array | None = None
                           ) -> jax.Array:
    """Focal-weighted squared error: mean over valid pixels and channels of w * e^2, e = pred - target,
    w = (|e| / max|e|)^gamma with the max over each image's valid pixels and channels, w detached.

    pred, target: (..., H, W, 3). mask: None, (...,) per image, or (..., H, W) per pixel (bool).
    gamma: Python float >= 0; gamma = 0 gives exactly the plain MSE (the paper's 'w/o focal'). Our interpretation
    of the paper's focal loss (docs/PAPER.md §7): errors near the image's worst get full weight, small errors
    are down-weighted, so hard (dynamic, ambiguous) regions dominate.
    """
    if gamma < 0:
        raise ValueError(f"focal gamma must be >= 0, got {gamma}")
    e = pred - target
    m = _pixel_mask(e.shape, mask)
    e2 = e * e
    if gamma == 0:
        w = jnp.ones_like(e2)
    else:
        ae = jax.lax.stop_gradient(jnp.abs(e) * m)
        emax = jnp.max(ae, axis=(-3, -2, -1), keepdims=True)
        w = jax.lax.stop_gradient(jnp.power(ae / jnp.maximum(emax, 1e-8), gamma))
    den = jnp.sum(jnp.broadcast_to(m, e2.shape))
    return jnp.sum(w * e2 * m) / jnp.maximum(den, 1.0)


def mse(pred: jax.Array, target: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean squared error over valid pixels and channels (mask as in ``focal_photometric_loss``)."""
    return focal_photometric_loss(pred, target, 0.0, mask)


def render_views(render_fn: RenderFn, gaussians, K: jax.Array, cam2world: jax.Array, height: int, width: int,
                 background) -> jax.Array:
    """Renders B scenes x V views in one call: gaussians with (B, N, ...) leaves, K (B, V, 3, 3), cam2world
    (B, V, 4, 4) -> rgb (B, V, height, width, 3).

    ``render_fn(gaussians, rig, height, width, background)`` must accept leading batch axes, as
    ``gem3d_jax.splat.render`` does (one flat sort and one kernel launch for the whole batch: faster than a vmap
    on GPU); wrap a single-scene renderer with ``vmap_render``."""
    bg = jnp.asarray(background, jnp.float32)
    return render_fn(gaussians, Rig(K=K, cam2world=cam2world), height, width, bg).rgb


def vmap_render(single_scene_fn: RenderFn) -> RenderFn:
    """Turns a single-scene ``render_fn(gaussians (N, ...), rig (V, ...), H, W, background)`` into one that takes
    a leading batch axis on the Gaussians and the rig (what ``render_views`` calls). The result has the
    single-scene output's 'rgb' (and 'alpha' / 'depth' where present) with a leading B axis."""

    def batched(gaussians, rig, height, width, background):
        def one(g, k, c):
            out = single_scene_fn(g, Rig(K=k, cam2world=c), height, width, background)
            return {f: getattr(out, f) for f in ("rgb", "alpha", "depth") if hasattr(out, f)}

        return types.SimpleNamespace(**jax.vmap(one)(gaussians, rig.K, rig.cam2world))

    return batched


# ---------------------------------------------------------------------------------------------------------------
# The pretraining loss


def _gt_sets(batch: Mapping[str, jax.Array], stage_ids) -> tuple[list, list]:
    pts, masks = [], []
    for i in stage_ids:
        if f"gt_points_{i}" not in batch:
            raise KeyError(f"batch is missing 'gt_points_{i}' (needed for point set {i})")
        pts.append(batch[f"gt_points_{i}"])
        masks.append(batch.get(f"gt_mask_{i}", jnp.ones(batch[f"gt_points_{i}"].shape[:2], bool)))
    return pts, masks


def validate_batch(batch: Mapping[str, Any], cfg, *, use_render: bool) -> None:
    """Host-side check of a pretraining batch (keys, shapes, GT sizes vs ``cfg.stage_sizes``, NaN/Inf).

    Raises KeyError / ValueError naming the bad key. Call it before the jitted step (e.g. on the first batch)."""
    for k in ("rgb", "points", "valid"):
        if k not in batch:
            raise KeyError(f"batch is missing {k!r}")
    rgb = np.asarray(batch["rgb"])
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"batch['rgb'] must be (B, H, W, 3), got {rgb.shape}")
    if np.asarray(batch["points"]).shape != rgb.shape or np.asarray(batch["valid"]).shape != rgb.shape[:3]:
        raise ValueError(f"batch['points'] / ['valid'] must be {rgb.shape} / {rgb.shape[:3]}, got "
                         f"{np.asarray(batch['points']).shape} / {np.asarray(batch['valid']).shape}")
    b = rgb.shape[0]
    sizes = cfg.stage_sizes
    for i, n in enumerate(sizes):
        if i not in cfg.recon.stage_ids:
            continue
        key = f"gt_points_{i}"
        if key not in batch:
            raise KeyError(f"batch is missing {key!r}")
        g = np.asarray(batch[key])
        if g.shape != (b, n, 3):
            raise ValueError(f"batch[{key!r}] must be ({b}, {n}, 3) (cfg.stage_sizes[{i}]), got {g.shape}")
        mk = f"gt_mask_{i}"
        if mk in batch and np.asarray(batch[mk]).shape != (b, n):
            raise ValueError(f"batch[{mk!r}] must be ({b}, {n}), got {np.asarray(batch[mk]).shape}")
    if use_render:
        for k in ("sup_rgb", "sup_K", "sup_cam2world", "sup_mask"):
            if k not in batch:
                raise KeyError(f"batch is missing {k!r} (needed with rendering on)")
        s = np.asarray(batch["sup_rgb"])
        if s.ndim != 5 or s.shape[0] != b or s.shape[-1] != 3:
            raise ValueError(f"batch['sup_rgb'] must be (B, V, H, W, 3), got {s.shape}")
        v = s.shape[1]
        for k, shp in (("sup_K", (b, v, 3, 3)), ("sup_cam2world", (b, v, 4, 4)), ("sup_mask", (b, v))):
            if np.asarray(batch[k]).shape != shp:
                raise ValueError(f"batch[{k!r}] must be {shp}, got {np.asarray(batch[k]).shape}")
    for k, v in batch.items():
        a = np.asarray(v)
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise ValueError(f"batch[{k!r}] holds NaN or Inf")


def pretrain_loss(model, batch: Mapping[str, jax.Array], *, render_fn: RenderFn | None, cfg, use_render: bool,
                  key: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """GEM3D's pretraining objective: L = rec_weight * L_rec + rend_weight * L_rend (L_rend only if ``use_render``).

    model: a ``GEM3D``; batch: see the module docstring; cfg: its ``GEM3DConfig``; use_render: Python bool (static):
    False builds no Gaussians and no render (no gradient from them: the paper's first-delta-steps phase and the
    'w/o splatting' ablation). key: unused (deterministic loss), accepted for a uniform train-step interface.
    Scenes whose crop was empty (extractor aux 'ok' False) or whose GT is empty are left out of every term.
    Returns (loss, metrics) with metrics: 'loss', 'rec' (sum of Chamfer terms, m^2), 'cd_0'.. per set,
    'cd_final', 'num_empty', and with rendering 'rend' (focal), 'mse', 'psnr', 'ssim' (if cfg.loss.log_ssim).
    """
    del key
    lc = cfg.loss
    out = model(batch["rgb"], batch["points"], batch["valid"], with_gaussians=use_render)
    stage_ids = cfg.recon.stage_ids
    gts, gmasks = _gt_sets(batch, stage_ids)
    ok = out["aux"]["ok"] & jnp.any(gmasks[-1], axis=-1)
    w = ok.astype(jnp.float32)
    rec, per = chamfer_loss(out["points"], gts, gmasks, weights=w)
    metrics = {"rec": rec, "cd_final": per[-1], "num_empty": out["aux"]["num_empty"]}
    for j, i in enumerate(stage_ids):
        metrics[f"cd_{i}"] = per[j]
    loss = lc.rec_weight * rec
    if use_render:
        if render_fn is None:
            raise ValueError("use_render=True needs a render_fn")
        tgt = batch["sup_rgb"]
        _, _, hs, ws, _ = tgt.shape
        pred = render_views(render_fn, out["gaussians"], batch["sup_K"], batch["sup_cam2world"], hs, ws,
                            lc.background)
        vmask = batch["sup_mask"].astype(bool) & ok[:, None]
        pmask = vmask[..., None, None]
        if "sup_pixel_mask" in batch:
            pmask = pmask & batch["sup_pixel_mask"].astype(bool)
        pmask = jnp.broadcast_to(pmask, tgt.shape[:-1])
        rend = focal_photometric_loss(pred, tgt, float(lc.focal_gamma), pmask)
        loss = loss + lc.rend_weight * rend
        flat_p = jax.lax.stop_gradient(pred).reshape(-1, hs, ws, 3)
        flat_t = tgt.reshape(-1, hs, ws, 3)
        flat_m = pmask.reshape(-1, hs, ws)
        metrics.update(rend=rend, mse=mse(jax.lax.stop_gradient(pred), tgt, pmask),
                       psnr=mean_psnr(flat_p, flat_t, flat_m))
        if lc.log_ssim and hs >= 11 and ws >= 11:
            s = ssim(flat_p, flat_t)
            vm = vmask.reshape(-1).astype(jnp.float32)
            metrics["ssim"] = jnp.sum(s * vm) / jnp.maximum(jnp.sum(vm), 1.0)
    metrics["loss"] = loss
    return loss, metrics


# ---------------------------------------------------------------------------------------------------------------
# Supervision views and schedules


def supervision_view_mask(available: jax.Array, num_views: int, key: jax.Array | None = None) -> jax.Array:
    """Chooses ``num_views`` of the available views per scene (the paper's 8 / 4 / 2-view ablation; 0 = none).

    available: (B, V) bool; key: None picks the first available views in order (deterministic, e.g. a fixed
    evenly spread subset stored in order), a key picks uniformly at random. Returns (B, V) bool with
    min(num_views, #available) True per scene."""
    available = jnp.asarray(available, bool)
    if num_views < 0:
        raise ValueError(f"num_views must be >= 0, got {num_views}")
    v = available.shape[-1]
    if key is None:
        score = -jnp.arange(v, dtype=jnp.float32)[None, :] + jnp.zeros(available.shape)
    else:
        score = jax.random.uniform(key, available.shape)
    score = jnp.where(available, score, -jnp.inf)
    rank = jnp.argsort(jnp.argsort(-score, axis=-1), axis=-1)
    return available & (rank < num_views)


def select_views(batch: Mapping[str, jax.Array], num_views: int, key: jax.Array | None = None) -> dict:
    """Returns a copy of ``batch`` whose sup_* arrays keep only ``num_views`` views per scene (V -> num_views),
    chosen among ``sup_mask`` (randomly with a key, else the first ones); fewer available -> padded with masked
    views. Rendering cost scales with V, so do this before the step rather than only masking."""
    if num_views <= 0:
        raise ValueError(f"select_views needs num_views >= 1, got {num_views} (use use_render=False for none)")
    avail = jnp.asarray(batch["sup_mask"], bool)
    b, v = avail.shape
    if key is None:
        score = jnp.broadcast_to(-jnp.arange(v, dtype=jnp.float32), (b, v))
    else:
        score = jax.random.uniform(key, (b, v))
    score = jnp.where(avail, score, -jnp.inf)
    k = min(num_views, v)
    _, idx = jax.lax.top_k(score, k)  # (B, k)
    out = dict(batch)
    take = jax.vmap(lambda x, i: x[i])
    for name in ("sup_rgb", "sup_K", "sup_cam2world", "sup_pixel_mask"):
        if name in batch:
            out[name] = take(jnp.asarray(batch[name]), idx)
    out["sup_mask"] = take(avail, idx)
    return out


def render_enabled(step: int, delta: int) -> bool:
    """Stage-wise decoupling (App. A.3): the rendering branch is on from step ``delta`` on (host-side, Python)."""
    return int(step) >= int(delta)


def repeats_at(step: int, total_steps: int, schedule=(4, 3, 2, 1)) -> int:
    """k consecutive steps per scene at ``step``: the schedule's entries over equal fractions of training
    (paper [4, 3, 2, 1]; the boundaries are not given, equal quarters are our choice)."""
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
    i = min(len(schedule) - 1, int(step) * len(schedule) // int(total_steps))
    return int(schedule[max(i, 0)])


# ---------------------------------------------------------------------------------------------------------------
# Functional train step


def init_train_state(model: nnx.Module, optimizer: optax.GradientTransformation, trainable=None
                     ) -> tuple[nnx.GraphDef, TrainState]:
    """Splits ``model`` into (graphdef, TrainState(step 0, params, rest, optimizer.init(params))).

    trainable: NNX filter of the trained parameters (default ``trainable_filter(model.cfg)``: all Params except a
    frozen DINOv2)."""
    if trainable is None:
        from gem3d_jax.pretrain.model import trainable_filter

        trainable = trainable_filter(getattr(model, "cfg", None))
    graphdef, params, rest = nnx.split(model, trainable, ...)
    return graphdef, TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest,
                                opt_state=optimizer.init(params))


def _tree_norm(t) -> jax.Array:
    """Global L2 norm of a pytree (one concatenation + one reduction: fewer ops to compile than one per leaf)."""
    leaves = [jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(t)]
    if not leaves:
        return jnp.zeros((), jnp.float32)
    flat = jnp.concatenate(leaves)
    return jnp.sqrt(jnp.sum(flat * flat))


def make_train_step(model_graphdef: nnx.GraphDef, optimizer: optax.GradientTransformation, cfg,
                    render_fn: RenderFn | None, use_render: bool, *, loss_fn: Callable | None = None,
                    jit: bool = True, donate: bool = True, compiler_options: dict | None = None) -> Callable:
    """Builds ``step(state: TrainState, batch, key) -> (state, metrics)`` for one phase (rendering on or off).

    loss_fn(model, batch, *, render_fn, cfg, use_render, key) -> (loss, metrics); default ``pretrain_loss``
    (the baseline passes ``baseline_loss``). The key is folded with the step (``fold_in(key, state.step)``), so
    pass the run's base key every time. Metrics add 'grad_norm', 'update_norm', 'param_norm'.
    Written for data parallelism: everything is per-scene or a mean over the batch, so jitting it with the
    batch sharded on a 1-D ('data',) mesh (NamedSharding) and the state replicated needs no change; with
    ``jit=False`` the raw function is returned for the caller to jit with its own shardings.
    ``donate``: donate the state's buffers (argument 0) to the update. ``compiler_options``: XLA options for
    ``jax.jit`` (tests pass ``{'xla_backend_optimization_level': 0}`` to compile faster on CPU).
    """
    if loss_fn is None:
        loss_fn = pretrain_loss
    use_render = bool(use_render)

    def step(state: TrainState, batch: Mapping[str, jax.Array], key: jax.Array):
        k = jax.random.fold_in(key, state.step)

        def objective(params):
            model = nnx.merge(model_graphdef, params, state.rest)
            return loss_fn(model, batch, render_fn=render_fn, cfg=cfg, use_render=use_render, key=k)

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(metrics, grad_norm=_tree_norm(grads), update_norm=_tree_norm(updates),
                       param_norm=_tree_norm(params))
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    if not jit:
        return step
    return jax.jit(step, donate_argnums=(0,) if donate else (), compiler_options=compiler_options)
