"""Saving and loading arbitrary pytrees of arrays (train states, nnx states) through orbax, by leaf.

NNX ``State`` objects and optax states nest in ways checkpoint formats handle differently across versions, so a
tree is stored as a flat dict of its leaves (``"00000"``, ``"00001"``, ...) and a ``paths.json`` beside the run
listing each leaf's key path. Restoring rebuilds the tree from a *live* template (same config => same structure),
and orbax checks every leaf's shape and dtype against the template.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np

from gem3d_jax import checkpoint as ckpt_lib


def flatten(tree: Any) -> tuple[dict, Any, list[str]]:
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    flat = {f"{i:05d}": leaf for i, (_, leaf) in enumerate(leaves_with_path)}
    names = [jax.tree_util.keystr(p) for p, _ in leaves_with_path]
    return flat, treedef, names


def unflatten(template: Any, flat: dict) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(flat) != len(leaves):
        raise ValueError(f"checkpoint holds {len(flat)} arrays but the model expects {len(leaves)}")
    return jax.tree_util.tree_unflatten(treedef, [flat[f"{i:05d}"] for i in range(len(leaves))])


def save_tree(ckptr: ckpt_lib.Checkpointer, step: int, tree: Any) -> None:
    flat, _, names = flatten(tree)
    paths = os.path.join(ckptr.workdir, "paths.json")
    if not os.path.exists(paths):
        ckpt_lib.write_json_atomic(paths, names)
    ckptr.save(step, flat)


def restore_tree(ckptr: ckpt_lib.Checkpointer, template: Any, step: int | None = None) -> Any:
    flat_t, _, _ = flatten(template)
    flat = ckptr.restore(flat_t, step)
    return unflatten(template, flat)


def save_params_npz(path: str, tree: Any, meta: dict | None = None) -> None:
    """A small, framework-free export (float arrays + JSON meta) of e.g. a teacher's parameters."""
    flat, _, names = flatten(tree)
    arrays = {k: np.asarray(v) for k, v in flat.items()}
    arrays["__names__"] = np.asarray(json.dumps(names))
    arrays["__meta__"] = np.asarray(json.dumps(meta or {}))
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_params_npz(path: str, template: Any) -> tuple[Any, dict]:
    with np.load(path) as z:
        flat = {k: z[k] for k in z.files if not k.startswith("__")}
        meta = json.loads(str(z["__meta__"])) if "__meta__" in z.files else {}
    leaves_t = jax.tree_util.tree_leaves(template)
    for i, t in enumerate(leaves_t):
        a = flat.get(f"{i:05d}")
        if a is None or tuple(a.shape) != tuple(t.shape):
            raise ValueError(
                f"{path}: array {i} has shape {None if a is None else a.shape}, the model expects {tuple(t.shape)}"
            )
    return unflatten(template, {k: jax.numpy.asarray(v) for k, v in flat.items()}), meta
