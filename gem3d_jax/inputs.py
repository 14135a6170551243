"""Checks of the arrays handed to the inference paths (the pretraining model's forward, ``Agent.act``, evaluation).

Which paths check (docs/CONTRACTS.md §1 gives the conventions checked):

* ``Extractor3D.__call__`` / ``GEM3D.__call__`` (gem3d_jax/pretrain/): rgb finite and in [0, 1], points finite where
  ``valid``, shapes; on concrete arrays (a call outside jit), before anything runs. Inside jit the values are
  abstract and cannot be checked on the host; the extractor then returns a flag instead, ``aux['bad_input']`` (B,)
  bool (a non-finite rgb pixel, or a non-finite point marked valid), which costs one reduction.
* ``Agent.act`` / ``Agent.logits`` (gem3d_jax/policy/agent.py): every key of the observation, its shape, finiteness,
  rgb in [0, 1], depth >= 0 and each frame's rig (``geometry.validate_rig``), before the compiled act function runs;
  a traced observation (an agent called inside someone else's jit) is not checked.
* ``gem3d_jax.evaluation.run_episodes``: its arguments before anything is compiled, then every rendered frame and
  every action the agent returns (one host transfer of arrays the loop reads anyway), naming the episode and the
  keyframe.
* Not checked: the train steps' inner values (the trainer checks every step's loss and refuses to checkpoint a
  non-finite state) and the splatting kernels (their inputs come from the checked model).

Every check raises ``gem3d_jax.errors.InputError`` (a ValueError) naming the key, the frame (batch index) and the
first bad element.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from gem3d_jax.errors import InputError

__all__ = ["is_concrete", "first_bad", "check_finite", "check_unit_interval"]


def is_concrete(*xs: Any) -> bool:
    """True when none of ``xs`` is a tracer (their values can be read on the host)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def first_bad(mask: np.ndarray) -> list[int]:
    """The index (a list) of the first True element of ``mask``."""
    return np.argwhere(mask)[0].tolist()


def _frame(idx: list[int], frame_axis: bool) -> str:
    return f"frame {idx[0]} (index {idx})" if frame_axis and idx else f"index {idx}"


def check_finite(name: str, x: Any, *, frame_axis: bool = True, where: np.ndarray | None = None) -> np.ndarray:
    """``x`` as a numpy array; InputError naming ``name`` and the first NaN / Inf (only where ``where`` is True when
    given). ``frame_axis``: axis 0 is the batch of frames (the message names the frame)."""
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        return a
    bad = ~np.isfinite(a)
    if where is not None:
        bad &= np.broadcast_to(np.asarray(where, bool).reshape(np.shape(where) + (1,) * (a.ndim - np.ndim(where))),
                               a.shape)
    if bad.any():
        i = first_bad(bad)
        raise InputError(f"{name} holds {int(bad.sum())} NaN / Inf value(s); the first at {_frame(i, frame_axis)} is "
                         f"{a[tuple(i)]}")
    return a


def check_unit_interval(name: str, x: Any, *, frame_axis: bool = True, atol: float = 1e-4) -> np.ndarray:
    """``check_finite`` plus every value in [0, 1] (rgb); InputError naming the first value outside."""
    a = check_finite(name, x, frame_axis=frame_axis)
    bad = (a < -atol) | (a > 1 + atol)
    if bad.any():
        i = first_bad(bad)
        raise InputError(f"{name} must lie in [0, 1] (rgb as float); {_frame(i, frame_axis)} is {a[tuple(i)]}")
    return a
