"""Orbax checkpoints with the config beside them.

Layout of a run directory::

    <workdir>/config.json          the full run config (gem3d_jax.config.to_dict), written atomically first
    <workdir>/ckpt/<step>/...      orbax checkpoints (atomic: orbax finalises a step by renaming its temp dir)
    <workdir>/metrics.jsonl        one JSON object per logged step (gem3d_jax.train_utils.MetricsLog)

We use orbax's ``CheckpointManager`` with ``StandardSave`` / ``StandardRestore`` (the API Flax's own examples
use; stable across orbax 0.12.x on both of our machines). Restores always go through an abstract target built
from the live model, so a checkpoint whose arrays do not fit the model fails loudly; ``check_config`` refuses a
run directory written under another config and names the mismatched fields.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from typing import Any, Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp

from gem3d_jax import config as config_lib
from gem3d_jax.errors import DataError, MissingDataError


class ConfigMismatchError(DataError):
    """A checkpoint was written under a config that differs in fields that matter."""


class CheckpointError(DataError):
    """A checkpoint that does not restore (truncated, corrupt, or of another model)."""


def write_json_atomic(path: str, obj: Any) -> None:
    """``obj`` as indented, key-sorted JSON, written atomically (see :func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default))


def write_text_atomic(path: str, text: str) -> None:
    """Writes text to ``path`` through a temporary file and a rename (a crash never leaves a half-written file)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".txt", dir=folder)
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, jax.Array):
        return np.asarray(o).tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_config_dict(workdir: str) -> dict | None:
    p = os.path.join(workdir, "config.json")
    if not os.path.exists(p):
        return None
    with open(p) as f:
        return json.load(f)


# Fields a resumed run may change: where it lives, how many devices it spreads over, the CPU compile level (XLA's
# optimisation level changes speed and float rounding, not what is computed) and the policy head's convolution path
# (the same convolution computed another way, e.g. a run started on a CPU resumed on a GPU).
RESUME_IGNORE = ("workdir", "train.devices", "train.fast_compile", "policy.conv_impl")


def check_config(workdir: str, cfg, ignore: Sequence[str] = ()) -> None:
    """Raise ConfigMismatchError if ``workdir`` holds a config that differs from ``cfg`` outside ``ignore``."""
    import warnings

    from gem3d_jax import rundir
    from gem3d_jax.errors import ConfigWarning

    old = read_config_dict(workdir)
    if old is None:
        return
    found, want = rundir.run_kind(old), getattr(cfg, "kind", None)
    if found and want and found != want:
        raise ConfigMismatchError(f"{workdir} is a {found} run directory, not a {want} one: use another --workdir")
    try:  # an older config.json lacks the fields added since: read it with their defaults before comparing
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConfigWarning)
            old = config_lib.to_dict(config_lib.from_dict(type(cfg), old))
    except (TypeError, ValueError):
        pass  # not a config of this kind: the raw diff below names the fields that differ
    d = config_lib.diff(old, cfg, ignore=ignore)
    if d:
        raise ConfigMismatchError(
            f"{workdir} was written under another config; mismatched fields: " + "; ".join(d)
            + ". Use another --workdir, or pass the same settings."
        )


class _DropSaveWaitNotice(logging.Filter):
    """Drops orbax's "Waiting for previous save to complete took N seconds" notice (logged through absl as a
    warning): our saves are synchronous (``save`` waits for each), so the wait it reports is expected, not a problem."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith("Waiting for previous save to complete")


_SAVE_WAIT_FILTER = _DropSaveWaitNotice()


class Checkpointer:
    """Save / restore pytrees of arrays at integer steps under ``<workdir>/ckpt``."""

    def __init__(self, workdir: str, max_to_keep: int | None = None, keep_steps: Sequence[int] = ()):
        """``max_to_keep=None`` keeps every saved step (the trainers save only at chosen steps)."""
        self.workdir = os.path.abspath(workdir)
        self.keep_steps = set(int(s) for s in keep_steps)
        opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._mgr = ocp.CheckpointManager(os.path.join(self.workdir, "ckpt"), options=opts)
        logging.getLogger("absl").addFilter(_SAVE_WAIT_FILTER)  # once: a filter object is added at most once

    def save(self, step: int, tree: Any, force: bool = True) -> None:
        self._mgr.save(int(step), args=ocp.args.StandardSave(tree), force=force)
        self._mgr.wait_until_finished()

    def all_steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def restore(self, target: Any, step: int | None = None) -> Any:
        """Restore into the structure/shapes/dtypes of ``target`` (arrays or ShapeDtypeStructs)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise MissingDataError(f"no checkpoint under {self.workdir}/ckpt")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        try:
            return self._mgr.restore(int(step), args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # noqa: BLE001  (orbax raises many types for a damaged step)
            raise CheckpointError(f"cannot restore checkpoint step {step} of {self.workdir}: {type(e).__name__}: "
                                  f"{str(e)[:300]}") from e

    def set_aside(self, step: int) -> str:
        """Moves checkpoint ``step`` (one that does not restore) to ``<workdir>/ckpt_unreadable/<step>_<time>`` so
        that the run can write that step again; returns the new path. Nothing is deleted."""
        src = os.path.join(self.workdir, "ckpt", str(int(step)))
        dst = os.path.join(self.workdir, "ckpt_unreadable", f"{int(step)}_{time.strftime('%Y%m%d-%H%M%S')}")
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        shutil.move(src, dst)
        self._mgr.reload()
        return dst

    def close(self) -> None:
        self._mgr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
