"""Lazy re-exports for the packages' ``__init__`` files: a re-exported name is imported from its module on first
use, so that importing one light module of a package (e.g. ``gem3d_jax.policy.config``, which needs no jax) does not
import the rest of it."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, tuple[str, ...]], namespace: dict):
    """``(__getattr__, __dir__, __all__)`` for ``package``, whose public names live in ``exports`` = {module: names};
    ``namespace`` is the package's ``globals()`` (a name is cached there on first use)."""
    module_of = {name: mod for mod, names in exports.items() for name in names}

    def __getattr__(name: str):
        mod = module_of.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{mod}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(module_of))

    return __getattr__, __dir__, sorted(module_of)
