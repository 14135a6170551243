"""Episodes on disk: one compressed ``.npz`` per episode, written atomically (temp file, fsync, rename).

Layout of ``<dir>/<task>/episode_<seed>_<index>.npz`` (``FORMAT_VERSION`` 1). N = stored frames (the reset
frame plus every valid control frame, at ``control_dt``), M = frames with images, V = views.

| key | shape / type | meaning |
|---|---|---|
| format_version | () int | ``FORMAT_VERSION`` |
| task, instruction, rig | () str | task name, language instruction, rig name ('front' or 'surround8') |
| expert_version | () int | the task's ``TaskEnv.expert_version`` at collection (optional: absent = 1) |
| variation, seed | () int | variation index; collection seed of this episode |
| control_dt | () float | seconds between stored frames (the keyframe rule's rate) |
| qpos, qvel | (N, nq), (N, nv) float32 | full MuJoCo state of every stored frame (re-render any rig later) |
| mocap_pos, mocap_quat | (N, 3), (N, 4) | gripper target |
| tcp_pos, tcp_quat | (N, 3), (N, 4) | actual gripper (TCP) pose, quat wxyz w >= 0 |
| finger_pos | (N, 2) | finger joint positions (m) |
| gripper_open, ignore_collisions | (N,) bool | gripper command; flag of the action being executed |
| keyframes | (K,) int | keyframe frame indices (PerAct's rule, envs/keyframes.py) |
| expert_pos, expert_quat, expert_open, expert_coll | (K_e, ...) | the expert's own keyframe actions |
| image_frames | (M,) int | frames with RGB-D: 0, every 10th frame, and the keyframes |
| rgb | (M, V, H, W, 3) uint8 | |
| depth | (M, V, H, W) uint16 | metric z-depth in units of ``DEPTH_SCALE`` (0.1 mm), 0 = no hit |
| seg | (M, V, H, W) int16 | geom id, -1 = background (optional) |
| K, cam2world | (V, 3, 3), (V, 4, 4) float32 | the rig (OpenCV convention, envs/cameras.py) |
| geom_rgba | (ngeom, 4) float32 | the episode's colours (variations), to re-render any rig from qpos |
| camera_names | (V,) str | |
| success | () bool | the task's success check at the end (failed expert episodes are not saved) |
"""

from __future__ import annotations

import dataclasses
import glob
import os
import tempfile
from typing import Any, Iterator

import numpy as np

FORMAT_VERSION = 1
DEPTH_SCALE = 1e-4  # metres per unit of the stored uint16 depth (max 6.55 m)
IMAGE_EVERY = 10  # frames between stored images, besides keyframes

REQUIRED_KEYS = (
    "format_version", "task", "instruction", "rig", "variation", "seed", "control_dt", "qpos", "qvel",
    "tcp_pos", "tcp_quat", "finger_pos", "gripper_open", "ignore_collisions", "keyframes", "image_frames",
    "rgb", "depth", "K", "cam2world",
)


def encode_depth(depth: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0)
    q = np.round(d / DEPTH_SCALE)
    if q.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"depth {d.max():.3f} m exceeds the storable maximum {np.iinfo(np.uint16).max * DEPTH_SCALE:.2f} m")
    return np.clip(q, 0, None).astype(np.uint16)


def decode_depth(depth_u16: np.ndarray) -> np.ndarray:
    return np.asarray(depth_u16, np.float32) * np.float32(DEPTH_SCALE)


def image_frames(num_frames: int, keyframes: list[int] | np.ndarray, every: int = IMAGE_EVERY) -> np.ndarray:
    """Frames that get RGB-D: 0, every ``every``-th frame, and all keyframes (sorted, unique)."""
    return np.unique(np.concatenate([np.arange(0, num_frames, every), np.asarray(keyframes, int)])).astype(np.int32)


def write_atomic(path: str, arrays: dict[str, Any]) -> str:
    """Write ``arrays`` as a compressed npz at ``path`` via a temp file in the same folder + fsync + rename,
    so a reader never sees a half-written episode and an interrupted run loses nothing already written."""
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"episode for {path} lacks required keys {missing}")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **{k: np.asarray(v) for k, v in arrays.items()})
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; datasets are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


@dataclasses.dataclass
class Episode:
    """A loaded episode: ``arrays`` as stored, plus decoded accessors."""

    path: str
    arrays: dict[str, np.ndarray]

    def __getitem__(self, k: str) -> np.ndarray:
        return self.arrays[k]

    @property
    def task(self) -> str:
        return str(self.arrays["task"])

    @property
    def instruction(self) -> str:
        return str(self.arrays["instruction"])

    @property
    def num_frames(self) -> int:
        return int(self.arrays["qpos"].shape[0])

    @property
    def keyframes(self) -> np.ndarray:
        return np.asarray(self.arrays["keyframes"], np.int64)

    @property
    def image_frames(self) -> np.ndarray:
        return np.asarray(self.arrays["image_frames"], np.int64)

    def image_slot(self, frame: int) -> int:
        """Index into rgb/depth of a frame that has images (KeyError otherwise)."""
        hit = np.nonzero(self.image_frames == frame)[0]
        if hit.size == 0:
            raise KeyError(f"frame {frame} of {self.path} has no stored images (image frames: {self.image_frames.tolist()})")
        return int(hit[0])

    def rgb(self, slot: int) -> np.ndarray:
        """(V,H,W,3) float32 in [0,1] of image slot ``slot``."""
        return self.arrays["rgb"][slot].astype(np.float32) / 255.0

    def depth(self, slot: int) -> np.ndarray:
        """(V,H,W) float32 metres."""
        return decode_depth(self.arrays["depth"][slot])


def read(path: str) -> Episode:
    """Load an episode, checking its format; raises ValueError naming the file on a corrupt or foreign file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError ...
        raise ValueError(f"cannot read episode {path}: {type(e).__name__}: {e}") from e
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path} is not a gem3d-jax episode (missing {missing})")
    if int(arrays["format_version"]) != FORMAT_VERSION:
        raise ValueError(f"{path} has format version {int(arrays['format_version'])}, expected {FORMAT_VERSION}")
    return Episode(path=path, arrays=arrays)


def expert_version(path: str) -> int:
    """The expert version an episode file was collected with (1 for files written before it was recorded)."""
    with np.load(path, allow_pickle=False) as z:
        return int(z["expert_version"]) if "expert_version" in z.files else 1


def list_episodes(root: str, task: str | None = None) -> list[str]:
    """Sorted episode paths under ``root`` (``root/<task>/episode_*.npz``; all tasks if ``task`` is None)."""
    pattern = os.path.join(root, task or "*", "episode_*.npz")
    return sorted(glob.glob(pattern))


def iter_episodes(root: str, task: str | None = None) -> Iterator[Episode]:
    for p in list_episodes(root, task):
        yield read(p)
