"""Run directories by kind: read a ``config.json`` into the right run schema, refusing a directory of another kind.

``config.json`` records its kind (``"kind": "pretrain"`` or ``"policy"``, docs/CONTRACTS.md §8); a directory written
before the field existed is recognised by its fields (a pretraining run has ``model`` / ``baseline`` / ``splat``
sections, a policy run ``policy`` and ``teacher``). :func:`read_run` converts an older config.json (missing fields
take their defaults) and so runs every domain check and the run type's ``validate(run)``. No jax is imported.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any

from gem3d_jax import config as config_lib
from gem3d_jax.errors import ConfigError, ConfigWarning, DataError, MissingDataError

__all__ = ["KINDS", "run_kind", "read_config", "read_run"]

KINDS = ("pretrain", "policy")
_WRITERS = {"pretrain": "python -m experiments.pretrain", "policy": "python -m experiments.policy"}
_MARKERS = {"pretrain": ("model", "baseline", "splat"), "policy": ("policy", "teacher")}
_NAMES = {"pretrain": "a pretraining run", "policy": "a policy run"}


def run_kind(d: dict) -> str | None:
    """'pretrain' | 'policy' for a run's config dict (its ``kind`` key, else its fields), None if neither."""
    k = d.get("kind")
    if k in KINDS:
        return k
    for kind, keys in _MARKERS.items():
        if all(key in d for key in keys):
            return kind
    return None


def read_config(workdir: str) -> dict:
    """The parsed ``<workdir>/config.json``; MissingDataError if there is none, DataError if it does not parse."""
    path = os.path.join(workdir, "config.json")
    if not os.path.isdir(workdir):
        raise MissingDataError(f"{workdir}: no such run directory")
    if not os.path.exists(path):
        raise MissingDataError(f"{workdir}: not a run directory (no config.json)")
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(d, dict):
        raise DataError(f"{path}: holds {type(d).__name__}, not a run config (a JSON object)")
    return d


def _schema(kind: str):
    if kind == "pretrain":
        from gem3d_jax.pretrain.config import PretrainRun

        return PretrainRun
    from gem3d_jax.policy.config import PolicyRun

    return PolicyRun


def read_run(workdir: str, kind: str | None = None, *, quiet: bool = True) -> Any:
    """The run config (``PretrainRun`` or ``PolicyRun``) of ``workdir``, checked. ``kind``: the kind the caller needs
    (None: whichever it is). A directory of another kind raises DataError saying what it is; a field outside its
    domain raises ConfigError naming ``<workdir>/config.json`` and the field. ``quiet``: ConfigWarnings of an existing
    run (e.g. an old short run whose rendering never started) are not repeated on every load."""
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    d = read_config(workdir)
    found = run_kind(d)
    if found is None:
        raise DataError(f"{workdir}/config.json is not a pretraining or policy run config (its top-level fields: "
                        f"{sorted(d)})")
    if kind is not None and found != kind:
        raise DataError(f"{workdir} is {_NAMES[found]} directory (config.json kind {found!r}), not {_NAMES[kind]}; "
                        f"give a directory written by {_WRITERS[kind]}")
    with warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore", ConfigWarning)
        try:
            return config_lib.from_dict(_schema(found), d)
        except ConfigError as e:
            raise ConfigError(f"{workdir}/config.json: {e.field}" if e.field else f"{workdir}/config.json", e.value,
                              e.allowed) from None


def teacher_of(run) -> Any:
    """The teacher (a ``PretrainRun``) of the policy run ``run`` for the methods that use one (None for the others),
    read from ``run.teacher`` and checked against the policy (``gem3d_jax.policy.config.validate(run, teacher)``):
    the path must be a pretraining run directory holding trained parameters (``export/params.npz`` or a
    checkpoint). Raises ConfigError / DataError / MissingDataError naming the field or the directory."""
    from gem3d_jax.policy import config as policy_config

    cfg = run.policy
    if not (cfg.uses_teacher or cfg.distill == "pretrain_finetune"):
        return None
    if not run.teacher:
        raise ConfigError("teacher", run.teacher, f"must name a pretraining run directory for policy.distill="
                                                  f"{cfg.distill!r} (python -m experiments.policy pretrains the "
                                                  "preset's own when none is given)")
    try:
        teacher = read_run(run.teacher, "pretrain")
    except DataError as e:  # name the field the path came from
        raise type(e)(f"teacher: {e}") from None
    ckpt = os.path.join(run.teacher, "ckpt")
    has_ckpt = os.path.isdir(ckpt) and any(n.isdigit() for n in os.listdir(ckpt))
    if not (os.path.exists(os.path.join(run.teacher, "export", "params.npz")) or has_ckpt):
        raise MissingDataError(f"teacher {run.teacher}: no trained parameters (no export/params.npz, no checkpoint); "
                               "finish its pretraining first")
    policy_config.validate(run, teacher)
    return teacher
