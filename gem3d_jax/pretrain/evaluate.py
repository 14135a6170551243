"""Held-out evaluation of a pretraining run (paper Table 5 / App. C.2).

For held-out frames (episodes never trained on) the model sees the single *front* view and predicts points and
Gaussians. We report

* Chamfer-L2 (m^2, both directions summed) of the final points against the full fused cloud of the frame's
  9 recorded views (cropped to the bounds);
* PSNR / SSIM of the splatted Gaussians on 18 virtual cameras that were never supervised
  (``envs.cameras.novel_rig``), against ground truth re-rendered from the stored qpos by the envs ray caster;
* input dependence: the matrix Chamfer(pred_a, gt_b) over held-out frames (a good model has its diagonal lowest;
  ``input_dependence_pairs`` counts the pairs of frames from different episodes that it orders right)
  and the Chamfer of an input-independent "training-mean" cloud (an FPS of the union of training GT clouds).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs import cameras
from gem3d_jax import geometry as geo
from gem3d_jax import metrics as metrics_lib
from gem3d_jax import rundir
from gem3d_jax import train_utils
from gem3d_jax.pretrain import data as data_lib
from gem3d_jax.pretrain.train import render_fn_for, restore_model, stage_sizes

FRONT_VIEW = 8  # index of the front camera in surround8 episodes


def _pick(n_total: int, n: int) -> np.ndarray:
    if n <= 0 or n >= n_total:
        return np.arange(n_total)
    return np.unique(np.linspace(0, n_total - 1, n).round().astype(int))


def predict(model, run, rgb, points, valid):
    """(points_final (B,N,3), point_mask (B,N), gaussians) for a batch of single views."""
    if run.method == "gem3d":
        out = model(rgb, points, valid, with_gaussians=True)
        pts = out["points"][-1]
        mask = jnp.ones(pts.shape[:2], bool) & out["aux"]["ok"][:, None]
    else:
        out = model(rgb, points, valid)
        pts, mask = out["points"], out["point_mask"]
    return pts, mask, out["gaussians"]


def evaluate(workdir: str, *, frames: int | None = None, novel_views: int = 18, novel_size: int | None = None,
             batch_size: int = 4, write_images: str | None = None, model=None) -> dict:
    """Metrics of a trained run on its held-out episodes. ``write_images``: a PNG path for renders vs GT.
    ``model``: the run's trained model when the caller holds it (``train(...)['model']``); else restored from
    ``workdir`` (its export, or its latest checkpoint)."""
    import envs

    if model is None:
        run, model = restore_model(workdir)
    else:
        run = rundir.read_run(workdir, "pretrain")
    bounds = run.model.bounds_array()
    sizes = stage_sizes(run)
    held = data_lib.load_frames(run.data, max(sizes), bounds, split="heldout")
    train = data_lib.load_frames(run.data, max(sizes), bounds, split="train")
    idx = _pick(held.num_frames, frames if frames is not None else run.train.eval_frames)
    H, W = held.rgb.shape[2:4]
    hs = novel_size or run.train.eval_height or H
    rig = cameras.novel_rig(hs, hs, novel_views)
    render = render_fn_for(run)
    n_final = sizes[-1]

    @functools.partial(jax.jit, compiler_options=train_utils.compiler_options(run.train))  # fast compile on CPU
    def forward(rgb, depth, K, c2w):
        pts, valid = jax.vmap(geo.backproject)(depth, K, c2w)
        p, m, g = predict(model, run, rgb, pts, valid)
        imgs = jax.vmap(lambda gg: render(gg, rig, hs, hs, run.model.loss.background).rgb)(g)
        return p, m, imgs

    preds, masks, renders = [], [], []
    for s in range(0, len(idx), batch_size):
        ids = idx[s : s + batch_size]
        rgb = jnp.asarray(held.rgb[ids, FRONT_VIEW], jnp.float32) / 255.0
        depth = jnp.asarray(held.depth[ids, FRONT_VIEW], jnp.float32) * 1e-4
        K = jnp.asarray(held.K[ids, FRONT_VIEW])
        c2w = jnp.asarray(held.cam2world[ids, FRONT_VIEW])
        n = len(ids)
        if n < batch_size:  # pad to one compiled shape
            pad = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], batch_size - n, 0)])
            rgb, depth, K, c2w = map(pad, (rgb, depth, K, c2w))
        p, m, im = forward(rgb, depth, K, c2w)
        preds.append(np.asarray(p)[:n])
        masks.append(np.asarray(m)[:n])
        renders.append(np.asarray(im)[:n])
    preds, masks, renders = np.concatenate(preds), np.concatenate(masks), np.concatenate(renders)

    # ground truth novel views, re-rendered from the stored state by the envs ray caster: one compiled, batched
    # program per task over its frames (eagerly, the kinematics and ray casting of each frame dispatched ~1,000
    # small ops and compiled most of them: 16 s of an empty-cache evaluation of 8 frames on 2 CPU cores)
    from envs import rollout

    gts = np.zeros((len(idx), novel_views, hs, hs, 3), np.float32)
    depths = np.zeros((len(idx), novel_views, hs, hs), np.float32)
    for task in dict.fromkeys(held.tasks[i] for i in idx):
        rows = [a for a, i in enumerate(idx) if held.tasks[i] == task]
        env = envs.load(task)
        q = jnp.asarray(held.qpos[idx[rows]])
        rgba = (jnp.asarray(held.rgba[idx[rows]]) if held.rgba.shape[1]
                else jnp.broadcast_to(jnp.asarray(env.mj_model.geom_rgba, jnp.float32), (len(rows), env.mj_model.ngeom, 4)))
        obs = rollout.compiled(env, "render_qpos", height=hs, width=hs, fast_compile=True)(q, rgba, rig)
        gts[rows], depths[rows] = np.asarray(obs.rgb), np.asarray(obs.depth)
    F = len(idx)
    masks_px = np.asarray(jax.jit(data_lib.inside_pixels)(
        jnp.asarray(depths), jnp.broadcast_to(jnp.asarray(rig.K), (F,) + rig.K.shape),
        jnp.broadcast_to(jnp.asarray(rig.cam2world), (F,) + rig.cam2world.shape), jnp.asarray(bounds)))

    from envs import episodes as ep_lib

    full, geoms = [], []
    for i in idx:
        ep = ep_lib.read(held.paths[i])
        has_seg = "seg" in ep.arrays
        c = data_lib.fused_cloud(ep, int(held.slots[i]), bounds, with_geoms=has_seg)
        full.append(c[0] if has_seg else c)
        geoms.append(c[1] if has_seg else None)
    # the fused clouds differ in size per frame: pad them to one shape (masked) so Chamfer compiles once
    full_pad, full_mask = _pad_clouds(full)
    cd_full = np.asarray(_chamfer_rows(jnp.asarray(preds), jnp.asarray(masks), full_pad, full_mask))
    gt_sub = held.gt[idx, :n_final]
    gt_sub_mask = held.gt_mask[idx, :n_final]
    cross = np.asarray(_cross_chamfer(jnp.asarray(preds), jnp.asarray(masks), jnp.asarray(gt_sub), jnp.asarray(gt_sub_mask)))
    # the input-independent baseline: FPS of the union of (a sample of) training GT clouds
    tr = train.gt[:, :n_final][train.gt_mask[:, :n_final]]
    rng = np.random.default_rng(0)
    tr = tr[rng.choice(len(tr), min(len(tr), 16384), replace=False)]
    mi, mv = geo.farthest_point_sample(jnp.asarray(tr), jnp.ones(len(tr), bool), n_final)
    mean_cloud = np.asarray(tr)[np.asarray(mi)]
    cd_mean = np.asarray(_chamfer_rows(jnp.broadcast_to(jnp.asarray(mean_cloud), (F,) + mean_cloud.shape),
                                       jnp.ones((F, mean_cloud.shape[0]), bool), full_pad, full_mask))
    # how well the points follow the movable objects (the episodes' segmentation names each point's geom)
    cover, cover_mean = [], []
    for a, i in enumerate(idx):
        if geoms[a] is None:
            continue
        env = envs.load(held.tasks[i])
        objs = movable_objects(env.mj_model, env.hand_body)
        cover.append(object_coverage(preds[a][masks[a]], full[a], geoms[a], objs))
        cover_mean.append(object_coverage(np.asarray(mean_cloud), full[a], geoms[a], objs))
    cover, cover_mean = _coverage_fractions(cover), _coverage_fractions(cover_mean)

    psnr_full, psnr, ssim = map(np.asarray, _image_metrics(jnp.asarray(renders), jnp.asarray(gts),
                                                           jnp.asarray(masks_px)))  # each (F, V)
    diag = np.diag(cross)
    pairs_ok = float("nan")
    # fraction of ordered pairs (a, b) of frames from *different* episodes (different object layouts) with
    # CD(pred_a, gt_a) < CD(pred_a, gt_b). Frames of one episode share the layout, so their pairs are coin flips
    # that say nothing about input dependence; with a single held-out episode every pair a != b counts.
    ep_of = [held.paths[i] for i in idx]
    pairs = [(a, b) for a in range(len(idx)) for b in range(len(idx)) if b != a and ep_of[a] != ep_of[b]]
    if not pairs:
        pairs = [(a, b) for a in range(len(idx)) for b in range(len(idx)) if b != a]
    if pairs:
        pairs_ok = float(np.mean([cross[a, a] < cross[a, b] for a, b in pairs]))
    res = {
        "method": run.method, "frames": int(len(idx)), "novel_views": int(novel_views), "novel_size": int(hs),
        "chamfer_full": float(np.mean(cd_full)), "chamfer_mean_cloud": float(np.mean(cd_mean)),
        "psnr": float(np.mean(psnr)), "psnr_full_image": float(np.mean(psnr_full[np.isfinite(psnr_full)])),
        "ssim": float(np.nanmean(ssim)),
        "input_dependence_pairs": pairs_ok,
        "object_coverage": cover, "object_coverage_min": min(cover.values()) if cover else float("nan"),
        "object_coverage_mean_cloud": cover_mean, "cover_radius": COVER_RADIUS,
        "cross_chamfer_diag": float(np.mean(diag)), "cross_chamfer_offdiag": float(np.mean(cross[~np.eye(len(idx), dtype=bool)])) if len(idx) > 1 else float("nan"),
    }
    if write_images:
        _write_strip(write_images, held, idx, renders, gts, preds, masks, full, np.asarray(bounds), res)
    return res


def _pad_clouds(clouds: list) -> tuple[jax.Array, jax.Array]:
    """[(P_i, 3)] -> (F, max P_i, 3) zero-padded and its (F, max P_i) validity mask."""
    n = max(len(c) for c in clouds)
    pts = np.zeros((len(clouds), n, 3), np.float32)
    ok = np.zeros((len(clouds), n), bool)
    for a, c in enumerate(clouds):
        pts[a, : len(c)], ok[a, : len(c)] = c, True
    return jnp.asarray(pts), jnp.asarray(ok)


COVER_RADIUS = 0.03  # metres: an object point counts as covered with a predicted point this close


def movable_objects(mj_model, gripper_body: int) -> dict[str, np.ndarray]:
    """The scene's movable objects: every body tree that has a joint, the gripper's excepted. Returns
    {root body name: (n,) int geom ids of the tree}."""
    roots = {int(mj_model.body_rootid[mj_model.jnt_bodyid[j]]) for j in range(mj_model.njnt)}
    roots.discard(int(mj_model.body_rootid[gripper_body]))
    geom_root = np.asarray(mj_model.body_rootid)[np.asarray(mj_model.geom_bodyid)]
    return {mj_model.body(r).name: np.nonzero(geom_root == r)[0] for r in sorted(roots)}


def object_coverage(pred: np.ndarray, cloud: np.ndarray, geoms: np.ndarray, objects: dict,
                    radius: float = COVER_RADIUS) -> dict[str, tuple[int, int]]:
    """For each object: (its ground-truth points with a predicted point within ``radius``, its points).

    pred (N, 3) predicted points; cloud (P, 3) the fused ground-truth cloud with geoms (P,) the geom id of each
    point; objects: :func:`movable_objects`."""
    out = {}
    for name, ids in objects.items():
        pts = cloud[np.isin(geoms, ids)]
        if len(pts) == 0:
            out[name] = (0, 0)
            continue
        d2 = np.min(np.sum((pts[:, None, :] - pred[None, :, :]) ** 2, -1), axis=1)
        out[name] = (int(np.sum(d2 <= radius**2)), len(pts))
    return out


def _coverage_fractions(counts: list[dict]) -> dict[str, float]:
    """Pooled over frames: {object: covered points / points} (objects never seen are left out)."""
    names = counts[0].keys() if counts else ()
    tot = {n: (sum(c[n][0] for c in counts), sum(c[n][1] for c in counts)) for n in names}
    return {n: hit / n_pts for n, (hit, n_pts) in tot.items() if n_pts > 0}


@jax.jit
def _chamfer_rows(preds, masks, clouds, cmasks):
    """(F,) Chamfer-L2 of each frame's prediction (F, N, 3) against its own cloud (F, P, 3), both masked: one
    compiled program for the frames (a jitted call per frame, indexing the padded clouds eagerly, compiled a
    dozen small programs of its own on an empty cache)."""
    return jax.vmap(geo.chamfer_l2)(preds, clouds, masks, cmasks)


@jax.jit
def _image_metrics(renders, gts, masks_px):
    """(F, V) PSNR over the whole image, PSNR over the pixels that see the workspace (the Gaussians cannot
    reproduce the floor outside the bounds; MSE floored at 1e-10) and SSIM (NaN below SSIM's 11-pixel window) of
    renders against ground truth (F, V, H, W, 3); one program, where eager metrics compiled one per operation."""
    psnr_full = metrics_lib.psnr(renders, gts)
    psnr = metrics_lib.psnr(renders, gts, mask=masks_px, min_mse=1e-10)
    ssim = metrics_lib.ssim(renders, gts) if renders.shape[-2] >= 11 else jnp.full_like(psnr, jnp.nan)
    return psnr_full, psnr, ssim


@jax.jit
def _cross_chamfer(preds, masks, gts, gmasks):
    f = lambda p, m: jax.vmap(lambda g, gm: geo.chamfer_l2(p, g, m, gm))(gts, gmasks)
    return jax.vmap(f)(preds, masks)


def _write_strip(path: str, held, idx, renders, gts, preds=None, masks=None, clouds=None, bounds=None,
                 res: dict | None = None, max_frames: int = 2, max_views: int = 8) -> None:
    """The picture of a pretraining run: per held-out frame, its input view, the predicted points next to the
    ground-truth cloud in 3D (coloured by height), then rendered unseen cameras over their ground truth; the title
    carries the metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nf = min(max_frames, len(idx))
    nv = min(max_views, renders.shape[1])
    three_d = preds is not None and clouds is not None
    c0 = 2 if three_d else 1  # columns before the novel views
    widths = [1.0] + ([2.2] if three_d else []) + [1.0] * nv
    fig = plt.figure(figsize=(1.7 * sum(widths), 3.4 * nf))
    gs = fig.add_gridspec(2 * nf, nv + c0, width_ratios=widths)
    for r in range(nf):
        i = idx[r]
        ax = fig.add_subplot(gs[2 * r, 0])
        ax.imshow(held.rgb[i, FRONT_VIEW])
        ax.set_title("input (front view)", fontsize=7)
        ax.axis("off")
        if three_d:
            for j, (pts, name) in enumerate(((preds[r][masks[r]], "predicted points"), (clouds[r], "ground truth"))):
                ax = fig.add_subplot(gs[2 * r + j, 1], projection="3d")
                sub = np.asarray(pts)[:: max(1, len(pts) // 4000)]
                ax.scatter(sub[:, 0], sub[:, 1], sub[:, 2], c=sub[:, 2], cmap="viridis", s=2.0, linewidths=0)
                if bounds is not None:
                    ax.set_xlim(bounds[0][0], bounds[1][0])
                    ax.set_ylim(bounds[0][1], bounds[1][1])
                    ax.set_zlim(bounds[0][2], bounds[0][2] + 0.35 * (bounds[1][2] - bounds[0][2]))
                ax.view_init(elev=35, azim=-160)
                ax.set_box_aspect(None, zoom=1.45)
                ax.set_axis_off()
                ax.set_title(f"{name} ({len(pts)})", fontsize=7)
        for v in range(nv):
            for j, img, name in ((0, renders[r, v], f"unseen cam {v}: ours"), (1, gts[r, v], "ground truth")):
                ax = fig.add_subplot(gs[2 * r + j, c0 + v])
                ax.imshow(np.clip(img, 0, 1))
                ax.axis("off")
                if r == 0:
                    ax.set_title(name, fontsize=7)
    if res:
        fig.suptitle(f"held-out frames: Chamfer-L2 {res['chamfer_full']:.2e} m$^2$ (training-mean cloud "
                     f"{res['chamfer_mean_cloud']:.2e}); {res['novel_views']} unseen cameras: PSNR {res['psnr']:.1f} "
                     f"dB, SSIM {res['ssim']:.2f} (renders at {res['novel_size']} px)"
                     + ("\nthe renders are still blurry at this training length; the points carry the geometry"
                        if res["psnr"] < 20 else ""), fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
