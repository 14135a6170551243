"""Keyframes from dense trajectories, by PerAct's heuristic (``keypoint_discovery``, re-implemented).

Frame i (i > 0) of a dense demonstration is a keyframe when
  * the gripper state changes between frames i-1 and i, or
  * i is the last frame, or
  * the gripper has *stopped*: every velocity is within ``stopping_delta`` of zero, no stop keyframe was
    taken in the previous 4 frames (the "stopped buffer"), the gripper state is unchanged over
    frames i-2 .. i+1, and i is not the second-to-last frame.
Afterwards, if the last two keyframes are adjacent, the second-to-last is dropped.

The velocities are the gripper's 8 dofs (``TabletopEnv.gripper_dofs``) at the control rate (20 Hz),
with ``stopping_delta`` = ``envs.world.STOPPED_VELOCITY``. The controller marks only moving frames and one
settled frame per executed keyframe as valid (envs/world.py), so on concatenated valid frames this rule
recovers one keyframe per executed keyframe action (tests/test_keyframes.py).

Demo augmentation (PerAct): every 10th frame starts a chain of keyframe targets (``demo_augmentation_starts``).
"""

from __future__ import annotations

import numpy as np

from envs.world import STOPPED_VELOCITY

STOP_BUFFER = 4


def discover_keyframes(
    gripper_open: np.ndarray, velocities: np.ndarray, stopping_delta: float = STOPPED_VELOCITY
) -> list[int]:
    """Keyframe indices of one dense trajectory.

    Args:
      gripper_open: (T,) bool, the gripper state at each frame.
      velocities: (T, ndof) velocities at each frame.
      stopping_delta: absolute tolerance under which every velocity counts as stopped.
    Returns:
      Increasing frame indices in [1, T-1].
    """
    g = np.asarray(gripper_open).astype(bool).reshape(-1)
    v = np.asarray(velocities, np.float64)
    T = g.shape[0]
    if v.shape[0] != T:
        raise ValueError(f"gripper_open has {T} frames but velocities has {v.shape[0]}")
    if T == 0:
        return []
    v = v.reshape(T, -1)
    small = np.all(np.abs(v) <= stopping_delta, axis=1)
    keyframes: list[int] = []
    buffer = 0
    prev = g[0]
    for i in range(T):
        second_to_last = i == T - 2
        unchanged = i >= 2 and i < T - 2 and g[i] == g[i + 1] and g[i] == g[i - 1] and g[i - 2] == g[i - 1]
        stopped = buffer <= 0 and small[i] and not second_to_last and unchanged
        buffer = STOP_BUFFER if stopped else buffer - 1
        last = i == T - 1
        if i != 0 and (g[i] != prev or last or stopped):
            keyframes.append(i)
        prev = g[i]
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes


def demo_augmentation_starts(num_frames: int, keyframes: list[int], every: int = 10) -> list[tuple[int, list[int]]]:
    """PerAct's demo augmentation: for every ``every``-th frame i that precedes the last keyframe, the chain of
    keyframes after i. Returns [(start_frame, [kf1, kf2, ...]), ...]; transitions are start->kf1, kf1->kf2, ..."""
    out = []
    for i in range(0, num_frames, every):
        chain = [k for k in keyframes if k > i]
        if chain:
            out.append((i, chain))
    return out


def compact_valid(dense_arrays: dict[str, np.ndarray], valid: np.ndarray) -> dict[str, np.ndarray]:
    """Concatenate the valid frames of per-keyframe dense records.

    dense_arrays: name -> (K, T, ...) arrays of one episode; valid: (K, T) bool. Returns name -> (N, ...)
    in time order.
    """
    v = np.asarray(valid, bool).reshape(-1)
    return {k: np.asarray(a).reshape((-1,) + np.asarray(a).shape[2:])[v] for k, a in dense_arrays.items()}
