"""Nested frozen-dataclass configs: presets, command-line overrides, JSON round trips and diffs.

Every experiment config is a tree of frozen dataclasses. ``apply_overrides(cfg, ["--train.steps", "100",
"--model.D=32"])`` sets any leaf from the command line (values parsed by the field's type: int, float,
bool, str, tuples as comma lists); an unknown field is an error that lists the valid ones. ``to_dict`` /
``from_dict`` give the JSON saved beside every checkpoint and result; ``diff`` names the fields in which two
configs differ (a checkpoint written under another config is refused with that list).

Domains (docs/CONTRACTS.md §8). Every config class declares what each of its fields accepts in a class attribute
``_domains`` (field name -> :class:`Domain`, built with :func:`count`, :func:`number`, :func:`one_of`, :func:`seq`,
``FLAG``, ...); building one (:class:`Checked`) runs :func:`check_domains` and then the class's cross-field
``_rules()``, so a config is checked whenever it is built: from a preset, from the command line (``apply_overrides``
sets all overrides of a section at once, then builds it) or from a ``config.json`` (``from_dict``). A refused value raises
``gem3d_jax.errors.ConfigError`` naming the dotted field, the value and what is allowed (``train.steps=0: must be an
int >= 1``). The rules that span a whole run (teacher vs policy, image size vs encoders) are each run type's
``validate(run)`` (``gem3d_jax.pretrain.config``, ``gem3d_jax.policy.config``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing
from typing import Any, Callable, Sequence

from gem3d_jax.errors import ConfigError


def _is_dc(x) -> bool:
    return dataclasses.is_dataclass(x) and not isinstance(x, type)


def to_dict(cfg) -> dict:
    """Nested plain dict (tuples become lists in JSON)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if _is_dc(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def _field_default(f: dataclasses.Field) -> Any:
    """A field's default value, without building the class it belongs to."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _field_types(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _bad_type(name: str, want: str, value: Any) -> ConfigError:
    return ConfigError(name, value, f"must be {want}")


def _coerce(value: Any, typ: Any, current: Any, name: str):
    """Convert ``value`` (str from the CLI, or JSON value) to the field's type (ConfigError if it does not parse)."""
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
        raise _bad_type(name, "a boolean (true / false)", value)
    if origin is tuple or isinstance(current, tuple):
        if isinstance(value, str):
            items = [x for x in value.replace("(", "").replace(")", "").replace("[", "").replace("]", "").split(",") if x.strip()]
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise _bad_type(name, "a list (comma separated on the command line)", value)
        targs = typing.get_args(typ)
        elem = targs[0] if targs else (type(current[0]) if current else str)
        if elem is Ellipsis:
            elem = str
        return tuple(_coerce(x.strip() if isinstance(x, str) else x, elem, None, name) for x in items)
    for t in (int, float, str):
        if typ is t or (typ is Any and isinstance(current, t)):
            if t is int and isinstance(value, float) and value.is_integer():
                return int(value)  # JSON may write 3.0 for 3
            if t is int and (isinstance(value, bool) or isinstance(value, float)
                             or (isinstance(value, str) and not value.strip().lstrip("+-").isdigit())):
                raise _bad_type(name, "an integer", value)
            if t is float and isinstance(value, bool):
                raise _bad_type(name, "a number", value)
            try:
                return t(value)
            except (TypeError, ValueError):
                raise _bad_type(name, "a number" if t is float else f"a {t.__name__}", value) from None
    return value


def from_dict(cls, d: dict, _path: str = ""):
    """Rebuild a config of type ``cls`` from ``to_dict`` output. Keys absent from ``d`` take their defaults (an
    older config.json); an unknown key or a value outside its domain raises ConfigError naming the dotted field."""
    if not isinstance(d, dict):
        raise ConfigError(_path.rstrip(".") or cls.__name__, d, f"must be a section (a JSON object) of "
                                                                  f"{cls.__name__} fields")
    names = [f.name for f in dataclasses.fields(cls)]
    extra = sorted(set(d) - set(names))
    if extra:
        raise ConfigError(f"{_path}{extra[0]}", d[extra[0]], f"is not a field of {cls.__name__} "
                          f"(unknown: {extra}; fields: {', '.join(names)})")
    hints = _field_types(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        cur = _field_default(f)
        if _is_dc(cur):
            kw[f.name] = from_dict(type(cur), d[f.name], f"{_path}{f.name}.")
        else:
            kw[f.name] = _coerce(d[f.name], hints.get(f.name, Any), cur, _path + f.name)
    return _build(cls, kw, _path)


def _build(cls_or_cfg, kw: dict, path: str):
    """``cls(**kw)`` (or ``dataclasses.replace(cfg, **kw)``), with a ConfigError's field renamed to its dotted path
    from the root ('policy.lr' rather than 'PolicyConfig.lr')."""
    cls = cls_or_cfg if isinstance(cls_or_cfg, type) else type(cls_or_cfg)
    try:
        return cls(**kw) if isinstance(cls_or_cfg, type) else dataclasses.replace(cls_or_cfg, **kw)
    except ConfigError as e:
        if not path:
            raise
        raise e.prefixed(path.rstrip("."), cls.__name__) from None


def _changes_tree(cfg, changes: Sequence[tuple[str, Any]]) -> dict:
    """The dotted ``(path, value)`` pairs as a nested dict, checked against ``cfg``'s fields and sections."""
    tree: dict = {}
    for path, value in changes:
        node, sub = cfg, tree
        parts = path.split(".")
        for i, head in enumerate(parts):
            names = [f.name for f in dataclasses.fields(node)]
            here = ".".join(parts[: i + 1])
            if head not in names:
                raise ConfigError(here, value, f"is not a config field of {type(node).__name__}; valid: "
                                               f"{', '.join(sorted(names))}")
            cur = getattr(node, head)
            last = i == len(parts) - 1
            if last and _is_dc(cur):
                raise ConfigError(here, value, f"is a section; set one of its fields, e.g. "
                                               f"{here}.{dataclasses.fields(cur)[0].name}")
            if not last and not _is_dc(cur):
                raise ConfigError(here, value, f"is not a section, so {path!r} does not exist")
            if last:
                sub[head] = value
            else:
                sub = sub.setdefault(head, {})
                node = cur
    return tree


def _rebuild(cfg, tree: dict, path: str = ""):
    hints = _field_types(type(cfg))
    kw = {}
    for name, ch in tree.items():
        cur = getattr(cfg, name)
        if isinstance(ch, dict):
            kw[name] = _rebuild(cur, ch, f"{path}{name}.")
        else:
            kw[name] = _coerce(ch, hints.get(name, Any), cur, path + name)
    return _build(cfg, kw, path)


def set_field(cfg, path: str, value):
    """Functional update of one (possibly nested) field given by a dotted path."""
    return _rebuild(cfg, _changes_tree(cfg, [(path, value)]))


def apply_overrides(cfg, argv: Sequence[str]):
    """Apply ``--a.b value`` / ``--a.b=value`` pairs. Returns the new config. Every section is rebuilt once with
    all of its overrides, so cross-field rules see the final values (``--policy.D 50 --policy.patch 5``)."""
    i = 0
    argv = list(argv)
    changes = []
    while i < len(argv):
        tok = argv[i]
        if not tok.startswith("--"):
            raise ConfigError("", tok, f"expected --field value pairs, got {tok!r}")
        key = tok[2:]
        if "=" in key:
            key, val = key.split("=", 1)
            i += 1
        else:
            if i + 1 >= len(argv):
                raise ConfigError(key.replace("-", "_"), None, f"missing value for {tok}")
            val = argv[i + 1]
            i += 2
        changes.append((key.replace("-", "_"), val))
    return _rebuild(cfg, _changes_tree(cfg, changes)) if changes else cfg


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


# --------------------------------------------------------------------------------------------------------- domains


@dataclasses.dataclass(frozen=True)
class Domain:
    """The values one config field accepts: ``test(value) -> bool`` and ``text``, the phrase after 'must be'."""

    test: Callable[[Any], bool]
    text: str

    def check(self, value: Any) -> str | None:
        """None if ``value`` is allowed, else 'must be <text>'."""
        try:
            ok = bool(self.test(value))
        except (TypeError, ValueError, OverflowError):
            ok = False
        return None if ok else f"must be {self.text}"


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


def count(lo: int = 1, hi: int | None = None) -> Domain:
    """An int in [lo, hi] (hi None: no upper limit). ``count()`` is 'an int >= 1'."""
    text = f"an int >= {lo}" if hi is None else f"an int in [{lo}, {hi}]"
    return Domain(lambda v: _is_int(v) and v >= lo and (hi is None or v <= hi), text)


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False) -> Domain:
    """A finite number (int or float) in the interval; ``lo_open`` / ``hi_open`` exclude the ends."""
    if lo is None and hi is None:
        text = "a finite number"
    elif hi is None:
        text = f"a finite number {'>' if lo_open else '>='} {lo:g}"
    elif lo is None:
        text = f"a finite number {'<' if hi_open else '<='} {hi:g}"
    else:
        text = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"

    def test(v):
        if not _is_real(v):
            return False
        x = float(v)
        return ((lo is None or (x > lo if lo_open else x >= lo)) and (hi is None or (x < hi if hi_open else x <= hi)))

    return Domain(test, text)


def one_of(*options) -> Domain:
    return Domain(lambda v: any(v == o and type(v) is type(o) for o in options),
                  "one of " + ", ".join(repr(o) for o in options))


def seq(elem: Domain, *, length: int | None = None, min_len: int = 1, max_len: int | None = None) -> Domain:
    """A tuple (or list) whose items are each in ``elem``: exactly ``length`` items, or between min_len and max_len."""
    if length is not None:
        n_text = f"{length} items"
    elif max_len is None:
        n_text = f"at least {min_len} item{'s' if min_len != 1 else ''}" if min_len else "any number of items"
    else:
        n_text = f"{min_len} to {max_len} items"

    def test(v):
        if not isinstance(v, (tuple, list)):
            return False
        n = len(v)
        if (length is not None and n != length) or n < min_len or (max_len is not None and n > max_len):
            return False
        return all(elem.check(x) is None for x in v)

    return Domain(test, f"a list of {n_text}, each {elem.text}")


def optional(d: Domain) -> Domain:
    return Domain(lambda v: v is None or d.check(v) is None, f"None or {d.text}")


def text(*, nonempty: bool = False) -> Domain:
    return Domain(lambda v: isinstance(v, str) and (bool(v.strip()) or not nonempty),
                  "a non-empty string" if nonempty else "a string")


def _is_box(v) -> bool:
    from gem3d_jax.geometry.bounds import Bounds  # numpy only

    if not isinstance(v, (tuple, list)) or len(v) != 6 or not all(_is_real(x) for x in v):
        return False
    try:
        Bounds.of(v)
    except (TypeError, ValueError):
        return False
    return True


FLAG = Domain(lambda v: isinstance(v, bool), "true or false")
BOUNDS = Domain(_is_box, "6 finite numbers (x0, y0, z0, x1, y1, z1) in metres with max > min on each axis")
LR = number(0.0, 1.0, lo_open=True)  # an AdamW step size: finite and > 0 (above 1 every update overshoots)
SEED = count(0, 2**31 - 1)  # jax.random.key and numpy generators take any non-negative int32 seed

# Image sides of every camera the project renders (CollectConfig, evaluation). Our cameras have a fixed 45-degree
# vertical field of view with square pixels, so the horizontal one is 2 atan((W / H) tan 22.5 deg): W / H is kept in
# [1/2, 2] (23 to 79 degrees; a 4 x 64 image would see 163 degrees). Below 16 px a pixel of the front camera spans
# over 5 cm of the table at 1 m, more than two voxels of the tiny preset's 2 cm grid, and the 2D encoder's stride-2
# stage has fewer than 8 rows; above 512 px (4x the paper's 128) an episode's stored RGB-D (~15 frames x 9 views)
# passes 150 MB.
IMAGE_MIN, IMAGE_MAX, IMAGE_MAX_ASPECT = 16, 512, 2.0
IMAGE_SIDE = count(IMAGE_MIN, IMAGE_MAX)


def check_image_size(height: Any, width: Any, names: tuple[str, str] = ("height", "width")) -> None:
    """ConfigError unless ``height`` and ``width`` are in ``IMAGE_SIDE`` with 1/2 <= width / height <= 2."""
    for name, v in zip(names, (height, width)):
        msg = IMAGE_SIDE.check(v)
        if msg:
            raise ConfigError(name, v, msg + " (pixels; see gem3d_jax.config.IMAGE_SIDE)")
    r = width / height
    if not 1.0 / IMAGE_MAX_ASPECT <= r <= IMAGE_MAX_ASPECT:
        fov = 2 * math.degrees(math.atan(r * math.tan(math.radians(22.5))))
        raise ConfigError(names[1], width, f"must be within a factor {IMAGE_MAX_ASPECT:g} of "
                                           f"{names[0].rsplit('.', 1)[-1]}={height} "
                                           f"(the cameras' 45-degree vertical field of view would be {fov:.0f} "
                                           f"degrees wide)")


def check_domains(cfg) -> None:
    """Checks every field of the dataclass ``cfg`` against its class's ``_domains`` table (sections are checked
    by their own class). Raises ConfigError('Class.field', value, 'must be ...'); a class with ``_cli_root = True``
    (a run) names its fields without the class, as the command line does."""
    cls = type(cfg)
    table = getattr(cls, "_domains", {})
    owner = "" if getattr(cls, "_cli_root", False) else cls.__name__ + "."
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if _is_dc(v) or f.name not in table:
            continue
        msg = table[f.name].check(v)
        if msg:
            raise ConfigError(owner + f.name, v, msg)


class Checked:
    """Base of the config dataclasses: building one checks every field against the class's ``_domains`` table
    (:func:`check_domains`), then runs its ``_rules()``, the cross-field rules (none by default)."""

    _domains: dict = {}

    def __post_init__(self):
        check_domains(self)
        self._rules()

    def _rules(self) -> None:
        pass


def undeclared_fields(cls) -> list[str]:
    """Fields of ``cls`` (not sections) without a domain, and domain entries that name no field (for the tests)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    table = getattr(cls, "_domains", {})
    missing = [n for n, f in fields.items() if n not in table and not _is_dc(_field_default(f))]
    return missing + [f"{n} (no such field)" for n in table if n not in fields]


@dataclasses.dataclass(frozen=True)
class CollectConfig(Checked):
    """The demonstrations a run collects for itself when its data folder lacks them (``experiments/``)."""

    auto: bool = True  # collect missing episodes before training
    episodes: int = 20  # per task (attempted; failed expert episodes are not saved)
    height: int = 64
    width: int = 64
    batch_size: int = 16
    seed: int = 0

    _domains = dict(auto=FLAG, episodes=count(), height=IMAGE_SIDE, width=IMAGE_SIDE, batch_size=count(), seed=SEED)

    def _rules(self) -> None:
        check_image_size(self.height, self.width, ("CollectConfig.height", "CollectConfig.width"))
