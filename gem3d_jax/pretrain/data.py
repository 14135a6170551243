"""Pretraining data: multi-view episodes on disk -> a device-resident frame table -> jitted batch assembly.

Every frame of a ``surround8`` episode that stores images (0, every 10th, keyframes) becomes one training frame
with 9 views (8 surrounding + front). Preparation (host, once per dataset and GT size, cached next to the
episode as ``<task>/.gt/<episode>.gt<N>_<hash>.npz``):

* the *fused* ground-truth cloud: all 9 views back-projected, cropped to the scene bounds;
* one farthest-point ordering of it, ``N = max(stage sizes)`` long. FPS is greedy, so the first ``n_i`` points
  of that ordering are exactly the FPS subset of size ``n_i``: one FPS serves every Chamfer stage
  (seeds + 3 SPD stages), as the paper asks ("subsets computed once ... and stored, not inside the train step").

Training batches are gathered on the device by ``make_batch`` from integer indices chosen on the host, so no
images cross the host-device boundary per step. The single input view is sampled per step from the recorded
views ('all': front + 8 surrounding; 'front': front only); the supervision views are the 8 surrounding cameras
(``num_sup_views`` 8/4/2 keep an evenly spread subset: the paper's view-count ablation).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import episodes as ep_lib
from gem3d_jax import geometry as geo
from gem3d_jax.pretrain.config import PretrainDataConfig  # noqa: F401  (re-exported)


def _frame_cloud(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, bounds: np.ndarray, seg: np.ndarray | None = None):
    """Fused, cropped world cloud (P, 3) of one frame's views. depth (V,H,W) metres. With ``seg`` (V,H,W) geom
    ids, returns (cloud, (P,) the geom id of each point)."""
    V, H, W = depth.shape
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pts, labels = [], []
    for v in range(V):
        z = depth[v]
        x = (j - K[v, 0, 2]) * z / K[v, 0, 0]
        y = (i - K[v, 1, 2]) * z / K[v, 1, 1]
        cam = np.stack([x, y, z], -1)[z > 0]
        world = cam @ c2w[v, :3, :3].T + c2w[v, :3, 3]
        pts.append(world)
        if seg is not None:
            labels.append(seg[v][z > 0])
    p = np.concatenate(pts, 0)
    inside = np.all((p >= bounds[0]) & (p <= bounds[1]), axis=-1)
    if seg is None:
        return p[inside].astype(np.float32)
    return p[inside].astype(np.float32), np.concatenate(labels)[inside]


def fused_cloud(ep: ep_lib.Episode, slot: int, bounds: np.ndarray, with_geoms: bool = False):
    """The full fused multi-view GT cloud (P, 3) of image slot ``slot`` (evaluation uses it whole); with
    ``with_geoms`` also the (P,) MuJoCo geom id of each point (the episode's stored segmentation)."""
    seg = np.asarray(ep["seg"][slot]) if with_geoms else None
    return _frame_cloud(ep.depth(slot), np.asarray(ep["K"]), np.asarray(ep["cam2world"]), bounds, seg)


def _gt_cache_path(path: str, n: int, bounds: np.ndarray, pool: int) -> str:
    """``<task dir>/.gt/<episode>.gt<n>_<hash>.npz`` (a subfolder, so episode listings never see it)."""
    h = hashlib.sha1(np.asarray(bounds, np.float32).tobytes() + str((n, pool)).encode()).hexdigest()[:8]
    folder, name = os.path.split(path)
    os.makedirs(os.path.join(folder, ".gt"), exist_ok=True)
    return os.path.join(folder, ".gt", name[: -len(".npz")] + f".gt{n}_{h}.npz")


def prepare_gt(ep: ep_lib.Episode, n: int, bounds: np.ndarray, pool: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(M, n, 3) FPS-ordered GT points and (M, n) masks for every image slot of ``ep`` (cached on disk)."""
    cache = _gt_cache_path(ep.path, n, bounds, pool)
    if os.path.exists(cache):
        try:
            with np.load(cache) as z:
                return z["points"], z["mask"]
        except Exception:
            pass  # a torn cache file: recompute
    rng = np.random.default_rng(seed)
    M = len(ep.image_frames)
    clouds = []
    for s in range(M):
        c = fused_cloud(ep, s, bounds)
        if c.shape[0] > pool:
            c = c[rng.choice(c.shape[0], pool, replace=False)]
        clouds.append(c)
    P = max(1, max(c.shape[0] for c in clouds))
    buf = np.zeros((M, P, 3), np.float32)
    valid = np.zeros((M, P), bool)
    for s, c in enumerate(clouds):
        buf[s, : c.shape[0]] = c
        valid[s, : c.shape[0]] = True
    idx, ok = _fps_batch(jnp.asarray(buf), jnp.asarray(valid), n)
    idx, ok = np.asarray(idx), np.asarray(ok)
    pts = np.take_along_axis(buf, idx[..., None], axis=1)
    _write_cache(cache, pts, ok)
    return pts, ok


def _write_cache(path: str, pts: np.ndarray, mask: np.ndarray) -> None:
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".npz", dir=os.path.dirname(path))
    with os.fdopen(fd, "wb") as f:
        np.savez(f, points=pts, mask=mask)
    os.replace(tmp, path)


_fps_cache: dict = {}


def _fps_batch(points: jax.Array, mask: jax.Array, n: int):
    key = (points.shape, n)
    if key not in _fps_cache:
        _fps_cache[key] = jax.jit(jax.vmap(lambda p, m: geo.farthest_point_sample(p, m, n)))
    return _fps_cache[key](points, mask)


@dataclasses.dataclass
class FrameTable:
    """All training (or held-out) frames of a dataset, as arrays ready to live on the device.

    rgb (F,V,H,W,3) uint8, depth (F,V,H,W) uint16 (episodes.DEPTH_SCALE), K (F,V,3,3), cam2world (F,V,4,4),
    gt (F,n,3), gt_mask (F,n), plus host-side bookkeeping: episode path, task and image slot of each frame.
    View order: 8 surrounding cameras then the front camera (index 8).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray
    gt: np.ndarray
    gt_mask: np.ndarray
    paths: list
    tasks: list
    slots: np.ndarray
    qpos: np.ndarray  # (F, nq) state of each frame (re-render novel views at evaluation)
    rgba: np.ndarray  # (F, ngeom, 4) the episode's colours (variations) for those re-renders

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    def device_arrays(self) -> dict:
        return {k: jnp.asarray(getattr(self, k)) for k in ("rgb", "depth", "K", "cam2world", "gt", "gt_mask")}


def load_frames(cfg: PretrainDataConfig, gt_size: int, bounds: np.ndarray, *, split: str = "train",
                max_episodes_per_task: int | None = None) -> FrameTable:
    """Read the episodes of ``cfg.tasks`` under ``cfg.root`` (surround8), split train/heldout, prepare GT."""
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    rows = {k: [] for k in ("rgb", "depth", "K", "cam2world", "gt", "gt_mask", "qpos", "rgba")}
    paths, tasks, slots = [], [], []
    shapes = set()
    for task in cfg.tasks:
        files = ep_lib.list_episodes(cfg.root, task)
        if not files:
            raise FileNotFoundError(
                f"no episodes of task {task!r} under {cfg.root}/{task}; collect them with "
                f"`python -m experiments.collect --task {task} --views surround8 --out {cfg.root}`"
            )
        n_held = min(cfg.heldout_episodes, max(len(files) - 1, 0))
        chosen = files[: len(files) - n_held] if split == "train" else files[len(files) - n_held :]
        if max_episodes_per_task:
            chosen = chosen[:max_episodes_per_task]
        for p in chosen:
            ep = ep_lib.read(p)
            if str(ep["rig"]) != "surround8":
                raise ValueError(f"{p} was recorded with rig {str(ep['rig'])!r}; pretraining needs 'surround8'")
            gt, gm = prepare_gt(ep, gt_size, bounds, cfg.fps_pool)
            M = len(ep.image_frames)
            shapes.add(ep["rgb"].shape[1:])
            rows["rgb"].append(ep["rgb"])
            rows["depth"].append(ep["depth"])
            rows["K"].append(np.repeat(np.asarray(ep["K"], np.float32)[None], M, 0))
            rows["cam2world"].append(np.repeat(np.asarray(ep["cam2world"], np.float32)[None], M, 0))
            rows["gt"].append(gt)
            rows["gt_mask"].append(gm)
            rows["qpos"].append(np.asarray(ep["qpos"], np.float32)[ep.image_frames])
            rgba = ep.arrays.get("geom_rgba")
            rows["rgba"].append(np.repeat(np.asarray(rgba if rgba is not None else np.zeros((0, 4)), np.float32)[None], M, 0))
            paths += [p] * M
            tasks += [task] * M
            slots.append(np.arange(M))
    if len(shapes) > 1:
        raise ValueError(f"episodes under {cfg.root} mix image shapes {sorted(shapes)}; collect them at one size")
    if not paths:
        raise FileNotFoundError(f"no {split} episodes under {cfg.root} for tasks {cfg.tasks}")
    nq = {r.shape[1] for r in rows["qpos"]}
    qpos = np.concatenate(rows["qpos"]) if len(nq) == 1 else np.zeros((len(paths), 0), np.float32)
    ng = {r.shape[1] for r in rows["rgba"]}
    rgba = np.concatenate(rows["rgba"]) if len(ng) == 1 else np.zeros((len(paths), 0, 4), np.float32)
    return FrameTable(
        rgb=np.concatenate(rows["rgb"]), depth=np.concatenate(rows["depth"]), K=np.concatenate(rows["K"]),
        cam2world=np.concatenate(rows["cam2world"]), gt=np.concatenate(rows["gt"]),
        gt_mask=np.concatenate(rows["gt_mask"]), paths=paths, tasks=tasks, slots=np.concatenate(slots), qpos=qpos,
        rgba=rgba,
    )


def sup_view_indices(num_sup_views: int, num_surround: int = 8) -> np.ndarray:
    """Evenly spread supervision views among the surrounding cameras (8 -> all, 4 -> every 2nd, 2 -> opposite)."""
    if num_sup_views < 0 or num_sup_views > num_surround:
        raise ValueError(f"num_sup_views must be in [0, {num_surround}], got {num_sup_views}")
    if num_sup_views == 0:
        return np.zeros((0,), np.int32)
    return np.round(np.arange(num_sup_views) * num_surround / num_sup_views).astype(np.int32)


def input_view_choices(input_views: str) -> np.ndarray:
    if input_views == "all":
        return np.arange(9, dtype=np.int32)
    if input_views == "front":
        return np.array([8], np.int32)
    raise ValueError(f"input_views must be 'all' or 'front', got {input_views!r}")


def frame_schedule(num_frames: int, steps: int, batch_size: int, repeats=(4, 3, 2, 1), seed: int = 0) -> np.ndarray:
    """(steps, batch) frame indices: each batch slot visits a frame for k consecutive steps, k following
    ``repeats`` over equal parts of training (paper: k = [4, 3, 2, 1]; boundaries not given: equal quarters).
    Frames are drawn by reshuffled passes over the table, deterministically from ``seed``."""
    rng = np.random.default_rng(seed)
    out = np.zeros((steps, batch_size), np.int64)
    stream: list[int] = []

    def draw():
        nonlocal stream
        if not stream:
            stream = list(rng.permutation(num_frames))
        return stream.pop()

    current = [draw() for _ in range(batch_size)]
    left = [0] * batch_size
    for s in range(steps):
        k = int(repeats[min(len(repeats) - 1, s * len(repeats) // max(steps, 1))])
        for b in range(batch_size):
            if left[b] <= 0:
                current[b] = draw()
                left[b] = k
            out[s, b] = current[b]
            left[b] -= 1
    return out


def make_batch(table: dict, frame_ids: jax.Array, input_view: jax.Array, sup_views: jax.Array, bounds) -> dict:
    """Assemble a pretraining batch on the device (jit me).

    table: ``FrameTable.device_arrays()``; frame_ids (B,), input_view (B,) int (index into the 9 views),
    sup_views (S,) int (indices among the 9 views); bounds (2, 3). Returns the batch dict of
    ``gem3d_jax.pretrain.losses``, with ``sup_pixel_mask`` = supervision pixels that see the workspace.
    """
    rgb_all = table["rgb"][frame_ids]  # (B, V, H, W, 3) uint8
    depth_all = table["depth"][frame_ids].astype(jnp.float32) * ep_lib.DEPTH_SCALE
    K = table["K"][frame_ids]
    c2w = table["cam2world"][frame_ids]
    take = lambda a: jnp.take_along_axis(a, input_view.reshape((-1,) + (1,) * (a.ndim - 1)), axis=1)[:, 0]
    rgb_in = take(rgb_all).astype(jnp.float32) / 255.0
    d_in = take(depth_all)
    K_in = take(K)
    c_in = take(c2w)
    points, valid = jax.vmap(geo.backproject)(d_in, K_in, c_in)
    batch = {"rgb": rgb_in, "points": points, "valid": valid}
    gt, gm = table["gt"][frame_ids], table["gt_mask"][frame_ids]
    batch["gt_full"] = gt
    batch["gt_full_mask"] = gm
    if sup_views.shape[0] > 0:
        batch["sup_rgb"] = rgb_all[:, sup_views].astype(jnp.float32) / 255.0
        batch["sup_K"] = K[:, sup_views]
        batch["sup_cam2world"] = c2w[:, sup_views]
        batch["sup_mask"] = jnp.ones(batch["sup_rgb"].shape[:2], bool)
        batch["sup_pixel_mask"] = inside_pixels(depth_all[:, sup_views], K[:, sup_views], c2w[:, sup_views], bounds)
    return batch


def inside_pixels(depth: jax.Array, K: jax.Array, c2w: jax.Array, bounds) -> jax.Array:
    """(..., H, W) bool: pixels whose surface point lies inside the scene bounds.

    The Gaussians live inside the bounds, so the floor and far walls a supervision camera also sees can never be
    reproduced; the photometric loss (and our masked PSNR) count only pixels that see the workspace (our choice:
    the paper does not say how it treats background pixels)."""
    lead = depth.shape[:-2]
    d = depth.reshape((-1,) + depth.shape[-2:])
    pts, valid = jax.vmap(geo.backproject)(d, K.reshape(-1, 3, 3), c2w.reshape(-1, 4, 4))
    ok = valid & geo.in_bounds(pts, jnp.asarray(bounds, jnp.float32))
    return ok.reshape(lead + depth.shape[-2:])


def split_gt(batch: dict, stage_sizes: Sequence[int]) -> dict:
    """Add ``gt_points_i`` / ``gt_mask_i`` (FPS prefixes of the stored ordering) for each stage size."""
    gt, gm = batch.pop("gt_full"), batch.pop("gt_full_mask")
    for i, n in enumerate(stage_sizes):
        batch[f"gt_points_{i}"] = gt[:, :n]
        batch[f"gt_mask_{i}"] = gm[:, :n]
    return batch
