"""Nested frozen-dataclass configs: presets, command-line overrides, JSON round trips and diffs.

Every experiment config is a tree of frozen dataclasses. ``apply_overrides(cfg, ["--train.steps", "100",
"--model.D=32"])`` sets any leaf from the command line (values parsed by the field's type: int, float,
bool, str, tuples as comma lists); an unknown field is an error that lists the valid ones. ``to_dict`` /
``from_dict`` give the JSON saved beside every checkpoint and result; ``diff`` names the fields in which two
configs differ (a checkpoint written under another config is refused with that list).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, Sequence


def _is_dc(x) -> bool:
    return dataclasses.is_dataclass(x) and not isinstance(x, type)


def to_dict(cfg) -> dict:
    """Nested plain dict (tuples become lists in JSON)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if _is_dc(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def _field_types(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _coerce(value: Any, typ: Any, current: Any, name: str):
    """Convert ``value`` (str from the CLI, or JSON value) to the field's type."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        typ = args[0] if len(args) == 1 else type(current) if current is not None else args[0]
        origin = typing.get_origin(typ)
    if typ is bool or isinstance(current, bool):
        if isinstance(value, bool):
            return value
        s = str(value).lower()
        if s in ("1", "true", "yes", "on"):
            return True
        if s in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{name}: expected a boolean, got {value!r}")
    if origin is tuple or isinstance(current, tuple):
        if isinstance(value, str):
            items = [x for x in value.replace("(", "").replace(")", "").replace("[", "").replace("]", "").split(",") if x.strip()]
        else:
            items = list(value)
        targs = typing.get_args(typ)
        elem = targs[0] if targs else (type(current[0]) if current else str)
        if elem is Ellipsis:
            elem = str
        return tuple(_coerce(x.strip() if isinstance(x, str) else x, elem, None, name) for x in items)
    for t in (int, float, str):
        if typ is t or (typ is Any and isinstance(current, t)):
            try:
                if t is int and isinstance(value, str) and not value.lstrip("-").isdigit():
                    raise ValueError
                return t(value)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected {t.__name__}, got {value!r}") from None
    return value


def from_dict(cls, d: dict):
    """Rebuild a config of type ``cls`` from ``to_dict`` output (unknown keys are an error)."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(d) - names
    if extra:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(extra)}")
    kw = {}
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        cur = getattr(defaults, f.name)
        if _is_dc(cur):
            kw[f.name] = from_dict(type(cur), d[f.name])
        else:
            kw[f.name] = _coerce(d[f.name], hints.get(f.name, Any), cur, f.name)
    return cls(**kw)


def set_field(cfg, path: str, value):
    """Functional update of one (possibly nested) field given by a dotted path."""
    head, _, rest = path.partition(".")
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ValueError(f"unknown config field {path!r} in {type(cfg).__name__}; valid: {sorted(names)}")
    cur = getattr(cfg, head)
    if rest:
        if not _is_dc(cur):
            raise ValueError(f"config field {head!r} is not a section, cannot set {path!r}")
        return dataclasses.replace(cfg, **{head: set_field(cur, rest, value)})
    if _is_dc(cur):
        raise ValueError(f"{path!r} is a section; set one of its fields, e.g. {path}.{dataclasses.fields(cur)[0].name}")
    hints = _field_types(type(cfg))
    return dataclasses.replace(cfg, **{head: _coerce(value, hints.get(head, Any), cur, path)})


def apply_overrides(cfg, argv: Sequence[str]):
    """Apply ``--a.b value`` / ``--a.b=value`` pairs. Returns the new config."""
    i = 0
    argv = list(argv)
    while i < len(argv):
        tok = argv[i]
        if not tok.startswith("--"):
            raise ValueError(f"expected --field value, got {tok!r}")
        key = tok[2:]
        if "=" in key:
            key, val = key.split("=", 1)
            i += 1
        else:
            if i + 1 >= len(argv):
                raise ValueError(f"missing value for {tok}")
            val = argv[i + 1]
            i += 2
        cfg = set_field(cfg, key.replace("-", "_"), val)
    return cfg


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        p = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, p + "."))
        else:
            out[p] = v
    return out


def diff(a, b, ignore: Sequence[str] = ()) -> list[str]:
    """Dotted names of the fields where configs (or their dicts) differ, with both values."""
    fa = flatten(a if isinstance(a, dict) else to_dict(a))
    fb = flatten(b if isinstance(b, dict) else to_dict(b))
    out = []
    for k in sorted(set(fa) | set(fb)):
        if any(k == p or k.startswith(p + ".") for p in ignore):
            continue
        va, vb = fa.get(k, "<absent>"), fb.get(k, "<absent>")
        if isinstance(va, (list, tuple)):
            va = list(va)
        if isinstance(vb, (list, tuple)):
            vb = list(vb)
        if va != vb:
            out.append(f"{k}: {va!r} != {vb!r}")
    return out


def dumps(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """The demonstrations a run collects for itself when its data folder lacks them (``experiments/``)."""

    auto: bool = True  # collect missing episodes before training
    episodes: int = 20  # per task (attempted; failed expert episodes are not saved)
    height: int = 64
    width: int = 64
    batch_size: int = 16
    seed: int = 0
