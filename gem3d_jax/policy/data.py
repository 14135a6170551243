"""Policy training data: keyframe transitions from demonstrations, gathered on the device per step.

From every episode (front rig, or a surround8 episode's front view) we build transitions (o, a*):

* the keyframe chain o_0 -> kf_1, kf_1 -> kf_2, ..., and
* PerAct's demo augmentation: every 10th frame i starts a chain, adding i -> (first keyframe after i).
  (PerAct appends the whole chain again for each start, duplicating the kf -> kf transitions; we keep each
  distinct (observation, target) pair once, which only changes their weighting.)

The action label of a transition to keyframe k is the gripper (TCP) pose at frame k, its gripper state at k and
the ignore-collisions flag of frame k-1 (PerAct: ``obs_tm1.ignore_collisions``). The teacher's o_{t+1} is the
observation at frame k. Proprio is PerAct's [gripper_open, finger_l, finger_r, time] at the observation, with the
time feature counting the keyframes already reached (0 at the first frame).

All image frames are stored once in a device-resident table; ``make_batch`` gathers a batch from transition ids
and back-projects depth on the device.

The joint 3D baselines (``PolicyConfig.aux``: GNFactor, ManiGaussian) also need the surround views of every frame:
``load_transitions(..., sup_views=True)`` reads surround8 episodes (the 8 ring cameras plus the front one, collected
from the same env seeds as the front-view demonstrations) and keeps the front view as the policy's observation and
the 8 others as supervision (``sup_rgb`` (F, 8, H, W, 3), ``sup_K``, ``sup_cam2world``).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import episodes as ep_lib
from envs import keyframes as kf_lib
from gem3d_jax import geometry as geo
from gem3d_jax.policy.config import PolicyDataConfig  # noqa: F401  (re-exported)

FRONT = "front"


def _front_index(ep: ep_lib.Episode) -> int:
    names = [str(n) for n in ep.arrays.get("camera_names", np.asarray([FRONT]))]
    if FRONT not in names:
        raise ValueError(f"{ep.path} has no '{FRONT}' camera (cameras: {names})")
    return names.index(FRONT)


def time_feature(t: np.ndarray | int, episode_length: int) -> np.ndarray:
    """PerAct's time feature in [-1, 1]: (1 - t / (L - 1)) * 2 - 1."""
    return (1.0 - np.asarray(t, np.float32) / (episode_length - 1)) * 2.0 - 1.0


def episode_transitions(ep: ep_lib.Episode, cfg: PolicyDataConfig) -> list[tuple[int, int, int]]:
    """(obs_frame, target_keyframe_frame, time_index) triples of one episode, distinct, in time order."""
    kfs = [int(k) for k in ep.keyframes]
    pairs = {}
    prev = 0
    for j, k in enumerate(kfs):
        pairs[(prev, k)] = j
        prev = k
    if cfg.demo_augmentation:
        for start, chain in kf_lib.demo_augmentation_starts(ep.num_frames, kfs, cfg.augmentation_every):
            t = sum(1 for k in kfs if k <= start)
            pairs.setdefault((start, chain[0]), t)
    return sorted((o, k, t) for (o, k), t in pairs.items())


@dataclasses.dataclass
class TransitionTable:
    """Frames (front view) and transitions of a dataset.

    frames: rgb (F,H,W,3) uint8, depth (F,H,W) uint16, K (F,3,3), cam2world (F,4,4);
    transitions: obs (T,) / next (T,) frame-table rows, proprio (T,4), lang_ids (T,L), lang_mask (T,L),
    action_pos (T,3), action_quat (T,4), action_grip (T,), action_coll (T,); host info: task, episode, frame ids.
    """

    frames: dict
    trans: dict
    info: list

    @property
    def num_transitions(self) -> int:
        return int(self.trans["obs"].shape[0])

    def device_arrays(self) -> dict:
        return {"frames": {k: jnp.asarray(v) for k, v in self.frames.items()},
                "trans": {k: jnp.asarray(v) for k, v in self.trans.items()}}


def _surround_indices(ep: ep_lib.Episode) -> list[int]:
    """The views of an episode other than the front one (ValueError if there are none: a front-only collection)."""
    names = [str(n) for n in ep.arrays.get("camera_names", np.asarray([FRONT]))]
    idx = [i for i, n in enumerate(names) if n != FRONT]
    if not idx:
        raise ValueError(f"{ep.path} has only the front view; the joint 3D baselines (policy.aux) need surround "
                         f"views: collect with `python -m experiments.collect --views surround8`")
    return idx


def load_transitions(cfg: PolicyDataConfig, tokenizer, sup_views: bool = False) -> TransitionTable:
    """Read episodes of ``cfg.tasks`` and build the transition table (raises naming a missing task folder).
    ``sup_views``: also keep every frame's surround views (see the module docstring)."""
    fr = {k: [] for k in ("rgb", "depth", "K", "cam2world") + (("sup_rgb", "sup_K", "sup_cam2world")
                                                                if sup_views else ())}
    tr = {k: [] for k in ("obs", "next", "proprio", "lang_ids", "lang_mask", "action_pos", "action_quat",
                          "action_grip", "action_coll")}
    info = []
    offset = 0
    shapes = set()
    for task in cfg.tasks:
        files = ep_lib.list_episodes(cfg.root, task)[: cfg.max_episodes]
        if not files:
            raise FileNotFoundError(
                f"no episodes of task {task!r} under {cfg.root}/{task}; collect them with "
                f"`python -m experiments.collect --task {task} --views front --out {cfg.root}`"
            )
        for p in files:
            ep = ep_lib.read(p)
            v = _front_index(ep)
            img = ep.image_frames
            row = {int(f): offset + i for i, f in enumerate(img)}
            shapes.add(ep["rgb"].shape[2:])
            fr["rgb"].append(ep["rgb"][:, v])
            fr["depth"].append(ep["depth"][:, v])
            fr["K"].append(np.repeat(np.asarray(ep["K"], np.float32)[v][None], len(img), 0))
            fr["cam2world"].append(np.repeat(np.asarray(ep["cam2world"], np.float32)[v][None], len(img), 0))
            if sup_views:
                sv = _surround_indices(ep)
                fr["sup_rgb"].append(ep["rgb"][:, sv])
                fr["sup_K"].append(np.repeat(np.asarray(ep["K"], np.float32)[sv][None], len(img), 0))
                fr["sup_cam2world"].append(np.repeat(np.asarray(ep["cam2world"], np.float32)[sv][None], len(img), 0))
            offset += len(img)
            ids, mask = tokenizer.encode(ep.instruction)
            g = np.asarray(ep["gripper_open"], bool)
            fingers = np.clip(np.asarray(ep["finger_pos"], np.float32), 0.0, 0.04)
            coll = np.asarray(ep["ignore_collisions"], bool)
            chain_obs = {0} | {int(f) for f in ep.keyframes}
            for o, k, t in episode_transitions(ep, cfg):
                if o not in row or k not in row:
                    raise ValueError(f"{p}: frames {o}/{k} have no stored images (image frames {img.tolist()})")
                tr["obs"].append(row[o])
                tr["next"].append(row[k])
                tr["proprio"].append(np.concatenate([[float(g[o])], fingers[o], [time_feature(t, cfg.episode_length)]]))
                tr["lang_ids"].append(ids)
                tr["lang_mask"].append(mask)
                tr["action_pos"].append(np.asarray(ep["tcp_pos"][k], np.float32))
                q = np.asarray(ep["tcp_quat"][k], np.float32)
                tr["action_quat"].append(q if q[0] >= 0 else -q)
                tr["action_grip"].append(bool(g[k]))
                tr["action_coll"].append(bool(coll[max(k - 1, 0)]))
                # chain: a keyframe-chain transition (o_0 or a keyframe -> the next keyframe), the kind a closed loop
                # sees; the others are demo-augmentation starts
                info.append({"task": task, "episode": p, "obs_frame": o, "target_frame": k, "time": t,
                             "chain": o in chain_obs})
    if len(shapes) > 1:
        raise ValueError(f"episodes under {cfg.root} mix image shapes {sorted(shapes)}; collect them at one size")
    frames = {k: np.concatenate(v) for k, v in fr.items()}
    trans = {k: np.asarray(v) for k, v in tr.items()}
    trans["obs"] = trans["obs"].astype(np.int32)
    trans["next"] = trans["next"].astype(np.int32)
    trans["proprio"] = trans["proprio"].astype(np.float32)
    return TransitionTable(frames=frames, trans=trans, info=info)


def frame_observations(frames: dict, rows: jax.Array):
    """Frames ``rows`` (B,) of the device frame table -> (rgb (B,H,W,3) in [0, 1], points (B,H,W,3), valid (B,H,W))."""
    rgb = frames["rgb"][rows].astype(jnp.float32) / 255.0
    depth = frames["depth"][rows].astype(jnp.float32) * ep_lib.DEPTH_SCALE
    points, valid = jax.vmap(geo.backproject)(depth, frames["K"][rows], frames["cam2world"][rows])
    return rgb, points, valid


def make_batch(table: dict, ids: jax.Array, with_next: bool = True, with_next_sup: bool = False) -> dict:
    """Gather transitions ``ids`` (B,) into the policy train step's batch dict (jit me). With a cached teacher table
    (``table['frames']['teacher']``) the batch also carries ``teacher_tokens`` (and ``next_teacher_tokens``); with
    surround views in the table, ``sup_rgb`` (B, V, H, W, 3) float32 [0, 1], ``sup_K``, ``sup_cam2world`` of o_t
    (and, ``with_next_sup``, ``next_sup_rgb`` of o_{t+1}: the same rig)."""
    t = jax.tree.map(lambda a: a[ids], table["trans"])
    rgb, points, valid = frame_observations(table["frames"], t["obs"])
    batch = {
        "rgb": rgb, "points": points, "valid": valid,
        "proprio": t["proprio"], "lang_ids": t["lang_ids"].astype(jnp.int32), "lang_mask": t["lang_mask"].astype(bool),
        "action_pos": t["action_pos"], "action_quat": t["action_quat"],
        "action_grip": t["action_grip"], "action_coll": t["action_coll"],
    }
    fr = table["frames"]
    if "sup_rgb" in fr:
        batch["sup_rgb"] = fr["sup_rgb"][t["obs"]].astype(jnp.float32) / 255.0
        batch["sup_K"], batch["sup_cam2world"] = fr["sup_K"][t["obs"]], fr["sup_cam2world"][t["obs"]]
        if with_next_sup:
            batch["next_sup_rgb"] = fr["sup_rgb"][t["next"]].astype(jnp.float32) / 255.0
    if "teacher" in table["frames"]:  # cached teacher tokens (distill.teacher_token_table): no o_{t+1} images needed
        batch["teacher_tokens"] = table["frames"]["teacher"][t["obs"]]
        if with_next:
            batch["next_teacher_tokens"] = table["frames"]["teacher"][t["next"]]
    elif with_next:
        batch["next_rgb"], batch["next_points"], batch["next_valid"] = frame_observations(table["frames"], t["next"])
    return batch


def sample_ids(key: jax.Array, step: int, num: int, batch_size: int) -> jax.Array:
    """Uniform transition ids for ``step``, a pure function of (key, step): resumed runs see the same data."""
    return jax.random.randint(jax.random.fold_in(key, step), (batch_size,), 0, num)
