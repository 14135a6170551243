"""Data parallelism over a 1-D ``('data',)`` device mesh with ``jax.jit`` + ``NamedSharding`` (no pmap).

The recipe (the same for pretraining, the policy, data collection and evaluation rollouts):

* a mesh of N devices (``make_mesh(N)``, default all visible);
* the batch (or scene) axis of every batch array is split over ``'data'`` (``put_batch`` / ``put_scenes``):
  device i holds rows [i B/N, (i + 1) B/N);
* the train state (parameters, optimizer state, step), the key and a frozen teacher are replicated
  (``put_replicated``); every device runs the whole model on its rows, XLA's SPMD partitioner inserts the
  all-reduce of the gradients (the losses are batch means) and the optimizer update runs replicated;
* the step is an ordinary function of (state, batch, key, ...) jitted once with those shardings
  (``shard_step``); nothing in the model or the loss knows about devices, so 1 device and N devices run the same
  program up to the reassociation of the batch reductions.

Batch size. The paper trains with a batch of 1 (pretraining and policy); we keep the **per-device** batch fixed, so
the global batch is ``per_device_batch x N`` (``global_batch_size``) and grows with the number of devices (weak
scaling). A run resumed on another number of devices therefore continues with another global batch.

Checkpoints. Replicated arrays are saved once by orbax; a checkpoint written from N devices restores on M devices
because the restore target carries the new mesh's sharding (``restore_on_mesh``), or restore to one device and
re-place with ``put_replicated``.

Rendering. ``splat.render`` bins a batch of scenes with one flat sort and (GPU) one Pallas kernel, neither of which
XLA's SPMD partitioner can split: it would gather the batch and render all of it on every device.
``sharded_render(render_fn, mesh)`` runs the renderer under ``jax.shard_map`` instead (each device renders its own
scenes); pass it as the pretraining step's ``render_fn``.

Several hosts: call ``jax.distributed.initialize()`` before anything else; ``make_mesh`` then spans every host's
devices and ``put_batch`` assembles the global batch from each process's local rows
(``jax.make_array_from_process_local_data``). Only the single-host path is tested here.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from gem3d_jax import train_utils

__all__ = [
    "DATA_AXIS",
    "make_mesh",
    "data_sharding",
    "replicated",
    "global_batch_size",
    "put_replicated",
    "put_batch",
    "put_scenes",
    "pad_scenes",
    "unpad_scenes",
    "shard_step",
    "shard_policy_step",
    "scene_parallel",
    "sharded_render",
    "restore_on_mesh",
    "rows_per_device",
    "collectives",
    "describe",
]

DATA_AXIS = "data"

make_mesh = train_utils.make_mesh  # (num_devices | None) -> Mesh over the first N devices, axis ('data',)
data_sharding = train_utils.data_sharding  # NamedSharding(mesh, P('data'))
replicated = train_utils.replicated  # NamedSharding(mesh, P())


def _path(p) -> str:
    return jax.tree_util.keystr(p) or "<root>"


def global_batch_size(per_device_batch: int, mesh: Mesh) -> int:
    """The global batch: ``per_device_batch`` rows on each of the mesh's devices (paper: 1 per device)."""
    if int(per_device_batch) < 1:
        raise ValueError(f"per-device batch size must be >= 1, got {per_device_batch}")
    return int(per_device_batch) * int(mesh.devices.size)


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """A full copy of every array of ``tree`` (state, key, teacher) on each device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def put_batch(batch: Any, mesh: Mesh) -> Any:
    """Splits the leading (batch) axis of every array of ``batch`` over the mesh's 'data' axis.

    batch: pytree of arrays (numpy or jax, e.g. the dicts of the pretraining / policy data pipelines), each of
    shape (B, ...) with B divisible by the number of devices; device i gets rows [i B/N, (i + 1) B/N).
    Raises ValueError naming the leaf for a scalar leaf or an indivisible B. With several processes, each passes
    its local rows (B_local, ...) and the result is the global (B_local x processes, ...) array.
    """
    n = int(mesh.devices.size)
    sh = data_sharding(mesh)
    multi = jax.process_count() > 1

    def put(path, x):
        shape = np.shape(x)
        if len(shape) == 0:
            raise ValueError(f"batch leaf {_path(path)} is a scalar: every batch array needs a leading batch axis "
                             f"(pass scalars as replicated arguments)")
        if multi:
            return jax.make_array_from_process_local_data(sh, np.asarray(x))
        if shape[0] % n:
            raise ValueError(f"batch leaf {_path(path)} has {shape[0]} rows, not divisible by {n} devices "
                             f"(use a global batch of per-device batch x {n}, or pad_scenes)")
        return jax.device_put(x, sh)

    return jax.tree_util.tree_map_with_path(put, batch)


def put_scenes(tree: Any, mesh: Mesh) -> Any:
    """``put_batch`` for simulation pytrees: env states (``envs.world.State``), keys (B,), keyframe actions, rigs
    with a leading scene axis. Any jitted, vmapped env function applied to the result (``envs.rollout.compiled``
    or ``scene_parallel``) runs data-parallel: each device steps its own scenes, without communication."""
    return put_batch(tree, mesh)


def pad_scenes(tree: Any, multiple: int) -> tuple[Any, int]:
    """Pads the leading scene axis of every leaf to a multiple of ``multiple`` (e.g. the device count) by
    repeating the last scene. Returns (padded tree, the original number of scenes B) for ``unpad_scenes``."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return tree, 0
    b = int(np.shape(leaves[0])[0])
    pad = (-b) % int(multiple)
    if pad == 0:
        return tree, b

    def one(path, x):
        if np.shape(x)[:1] != (b,):
            raise ValueError(f"leaf {_path(path)} has leading axis {np.shape(x)[:1]}, the others {b}")
        idx = np.concatenate([np.arange(b), np.full((pad,), b - 1)])
        return x[idx]

    return jax.tree_util.tree_map_with_path(one, tree), b


def unpad_scenes(tree: Any, n: int) -> Any:
    """The first ``n`` scenes of every leaf (undoes ``pad_scenes``)."""
    return jax.tree.map(lambda x: x[:n], tree)


def shard_step(step: Callable, mesh: Mesh, *, batch_argnums: Sequence[int] = (1,),
               donate_argnums: Sequence[int] = (0,), out_shardings: Any = "replicated",
               compiler_options: dict | None = None) -> Callable:
    """Jits an unjitted train step for data parallelism on ``mesh``.

    step: e.g. ``pretrain.losses.make_train_step(..., jit=False)`` ``(state, batch, key) -> (state, metrics)``
      or ``policy.train_step.make_train_step(...).pure`` ``(state, batch, key, teacher_state) -> (state, metrics)``.
    batch_argnums: the arguments whose leaves are split on 'data' along axis 0 (every leaf needs a leading batch
      axis); all other arguments (state, key, teacher state) are replicated.
    donate_argnums: arguments whose buffers the update may reuse (the state).
    out_shardings: 'replicated' (default: new state and scalar metrics on every device) or any ``jax.jit``
      out_shardings value.
    Returns the ``jax.jit`` function (``.lower(...)`` works for AOT inspection). Arguments are re-placed to the
    declared shardings when they arrive as host arrays; device arrays should already be placed with
    ``put_batch`` / ``put_replicated`` (a committed array on other devices is an error, as with any jit).
    """
    import inspect

    n_args = len(inspect.signature(step).parameters)
    batch_argnums = tuple(int(i) for i in batch_argnums)
    if any(i < 0 or i >= n_args for i in batch_argnums):
        raise ValueError(f"batch_argnums {batch_argnums} out of range for a step of {n_args} arguments")
    rep, dat = replicated(mesh), data_sharding(mesh)
    in_sh = tuple(dat if i in batch_argnums else rep for i in range(n_args))
    out_sh = rep if isinstance(out_shardings, str) and out_shardings == "replicated" else out_shardings
    return jax.jit(step, in_shardings=in_sh, out_shardings=out_sh, donate_argnums=tuple(donate_argnums),
                   compiler_options=compiler_options)


def shard_policy_step(step: Callable, mesh: Mesh, *, donate: bool = True,
                      compiler_options: dict | None = None) -> Callable:
    """Data-parallel form of a policy ``make_train_step(graphdef, cfg, teacher)`` result.

    Returns ``fn(train_state, batch, key) -> (train_state, metrics)`` (the policy loop's call) whose jitted
    program (``fn.jitted(ts, batch, key, teacher_state)``) takes the batch split on 'data' and the train state,
    key and frozen teacher replicated; the teacher state is placed on the mesh once (``fn.teacher_state``)."""
    if not hasattr(step, "pure"):
        raise ValueError("shard_policy_step needs the result of policy.train_step.make_train_step (with .pure)")
    jitted = shard_step(step.pure, mesh, batch_argnums=(1,), donate_argnums=(0,) if donate else (),
                        compiler_options=compiler_options)
    t_state = None if step.teacher_state is None else put_replicated(step.teacher_state, mesh)

    def fn(ts, batch, key):
        return jitted(ts, batch, key, t_state)

    fn.jitted = jitted
    fn.pure = step.pure
    fn.teacher_state = t_state
    fn.mesh = mesh
    fn.trace_count = getattr(step, "trace_count", None)
    return fn


def scene_parallel(fn: Callable, mesh: Mesh, in_axes: int | Sequence[int | None] = 0) -> Callable:
    """``jax.jit(jax.vmap(fn, in_axes))`` in which every device runs ``fn`` on its own scenes only.

    fn: a single-scene function, e.g. ``env.reset`` (key, variation), ``env.execute`` (state, keyframe),
    ``env.success`` (state) or ``lambda s, rig: env.render(s, rig, h, w)`` with in_axes (0, None).
    in_axes: 0 (every argument has a leading scene axis) or a tuple of 0 / None per argument (None: the same
    value for every scene, replicated). Every output has the leading scene axis, split on 'data'. The number of
    scenes must be divisible by the device count (``pad_scenes``).

    Why ``jax.shard_map`` rather than only placing the inputs with ``put_scenes`` (which also works: the jitted
    ``envs.rollout.compiled`` functions then run sharded): under ``vmap`` a ``while_loop`` with a per-scene trip
    count (MJX's solver, the keyframe controller) runs until *every* scene is done, and with the batch split by
    XLA's SPMD partitioner that global "any scene left?" test is an all-reduce per iteration. Under shard_map
    each device loops over its own scenes and the compiled program has no collective at all.
    """
    axes = (in_axes,) if isinstance(in_axes, int) else tuple(in_axes)
    if any(a not in (None, 0) for a in axes):
        raise ValueError(f"scene_parallel needs in_axes of 0 or None per argument, got {in_axes}")
    n = int(mesh.devices.size)
    vf = jax.vmap(fn, in_axes=in_axes)

    def run(*args):
        mapped = [True] * len(args) if isinstance(in_axes, int) else [a is not None for a in axes]
        if len(mapped) != len(args):
            raise ValueError(f"scene_parallel: {len(args)} arguments for in_axes {in_axes}")
        for i, (m, arg) in enumerate(zip(mapped, args)):
            for path, leaf in jax.tree_util.tree_flatten_with_path(arg)[0] if m else ():
                if np.ndim(leaf) == 0 or np.shape(leaf)[0] % n:
                    raise ValueError(f"scene_parallel: argument {i} leaf {_path(path)} of shape {np.shape(leaf)} "
                                     f"has no leading scene axis divisible by {n} devices (see pad_scenes)")
        specs = tuple(P(DATA_AXIS) if m else P() for m in mapped)
        return jax.shard_map(vf, mesh=mesh, in_specs=specs, out_specs=P(DATA_AXIS), check_vma=False)(*args)

    return jax.jit(run)


def sharded_render(render_fn: Callable, mesh: Mesh) -> Callable:
    """Wraps a batched renderer so that each device renders only its own scenes (``jax.shard_map``).

    render_fn(gaussians (B, N, ...), rig (K (B, V, 3, 3), cam2world (B, V, 4, 4)), height, width, background)
    -> obj with ``.rgb`` (B, V, H, W, 3): the renderer ``pretrain.losses.render_views`` calls, e.g.
    ``functools.partial(gem3d_jax.splat.render, backend=...)`` or ``losses.vmap_render(single_scene_fn)``.
    Returns a renderer of the same signature and result (a dataclass result such as ``SplatOutput`` keeps its type,
    anything else becomes a ``SimpleNamespace`` of its array fields) whose scene axis B is split on 'data': each
    device runs ``render_fn`` on its B/N scenes, and gradients flow as before. A rig without the scene axis
    (K (V, 3, 3)) and a (3,) background are used by every device. B must be divisible by the device count.

    Why: ``splat.render`` bins a whole batch with one flat sort and, on GPU, rasterises it with one Pallas kernel.
    XLA's SPMD partitioner can split neither (a custom call is opaque to it, and the flat sort mixes scenes), so
    under plain ``jax.jit`` sharding it gathers the batch and renders all of it on every device (on CPU: an
    all-gather and a collective-permute in the compiled pretraining step). Pass the wrapped renderer as the train
    step's ``render_fn``.
    """
    import dataclasses
    import types

    from gem3d_jax.geometry.camera import Rig

    n = int(mesh.devices.size)
    dat = P(DATA_AXIS)

    def fn(gaussians, rig, height: int, width: int, background=(0.0, 0.0, 0.0)):
        b = int(np.shape(jax.tree.leaves(gaussians)[0])[0])
        if b % n:
            raise ValueError(f"sharded_render: {b} scenes are not divisible by {n} devices")
        bg = jnp.asarray(background, jnp.float32)
        rig_spec = Rig(K=dat if np.ndim(rig.K) == 4 else P(), cam2world=dat if np.ndim(rig.cam2world) == 4 else P())
        bg_spec = dat if bg.ndim == 2 else P()
        box: dict = {}

        def body(g, r, bgl):
            out = render_fn(g, r, height, width, bgl)
            box["type"] = type(out)
            if dataclasses.is_dataclass(out):
                return {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
            return {k: v for k, v in vars(out).items() if hasattr(v, "shape")}

        fields = jax.shard_map(body, mesh=mesh, in_specs=(dat, rig_spec, bg_spec), out_specs=dat,
                               check_vma=False)(gaussians, rig, bg)
        cls = box["type"]
        return cls(**fields) if dataclasses.is_dataclass(cls) else types.SimpleNamespace(**fields)

    fn.wrapped = render_fn
    fn.mesh = mesh
    return fn


def restore_on_mesh(ckptr, template: Any, mesh: Mesh, step: int | None = None) -> Any:
    """Restores a ``state_io.save_tree`` checkpoint (written from any number of devices) replicated on ``mesh``.

    ckptr: a ``gem3d_jax.checkpoint.Checkpointer``; template: a tree of the same structure as the saved one, either
    live arrays (e.g. a freshly initialised TrainState, on any device) or ``jax.ShapeDtypeStruct`` leaves (e.g. from
    ``jax.eval_shape`` of the initialiser, which computes nothing). Every leaf becomes a ShapeDtypeStruct with the
    replicated sharding of ``mesh``, so orbax reads each array straight onto the new devices. step: None = latest.
    """
    from gem3d_jax import state_io

    rep = replicated(mesh)

    def target(x):
        if hasattr(x, "shape") and hasattr(x, "dtype") and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.ShapeDtypeStruct(tuple(x.shape), x.dtype, sharding=rep)
        return put_replicated(x, mesh) if isinstance(x, jax.Array) else x

    return state_io.restore_tree(ckptr, jax.tree.map(target, template), step)


def rows_per_device(x: jax.Array) -> dict[str, int]:
    """{device: number of rows of axis 0 it holds} of a (placed) array (diagnostics and tests)."""
    return {str(s.device): int(s.data.shape[0]) if s.data.ndim else 1 for s in x.addressable_shards}


def collectives(compiled_text: str) -> dict[str, int]:
    """Counts of the collective ops in a compiled program's HLO text (``jitted.lower(...).compile().as_text()``)."""
    ops = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute")
    return {op: compiled_text.count(f" {op}(") + compiled_text.count(f" {op}-start(") for op in ops}


def describe(mesh: Mesh, per_device_batch: int | None = None) -> str:
    """One line for logs, e.g. "data-parallel over 2 devices (cpu:0, cpu:1); global batch 2 = 1 x 2"."""
    devs = list(mesh.devices.flat)
    s = f"data-parallel over {len(devs)} device(s) ({', '.join(f'{d.platform}:{d.id}' for d in devs)})"
    if per_device_batch is not None:
        s += f"; global batch {global_batch_size(per_device_batch, mesh)} = {per_device_batch} x {len(devs)}"
    return s
