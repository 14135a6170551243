"""The pretraining loop: GEM3D (or the ManiGaussian-style baseline) on collected multi-view episodes.

One jit-compiled train step per phase (geometry only for the first ``render_delta`` steps, then geometry +
rendering), driven by the shared loop (``gem3d_jax.trainer.run``: resume, metrics JSONL, progress bar, NaN guard,
checkpoints); data order, views and keys are pure functions of the seed and the step, so a resumed run reproduces the
uninterrupted one. The run's episodes must exist (``experiments/`` collects missing ones).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import config as config_lib
from gem3d_jax import parallel, rundir, state_io, train_utils, trainer
from gem3d_jax.errors import ConfigError, MissingDataError
from gem3d_jax.pretrain import data as data_lib
from gem3d_jax.pretrain import losses
from gem3d_jax.pretrain.baseline import ManiGaussianBaseline, baseline_loss
from gem3d_jax.pretrain.config import PretrainRun
from gem3d_jax.pretrain.model import GEM3D


def build_model(run, seed: int | None = None):
    """The run's model (GEM3D or the baseline), freshly initialised."""
    seed = run.train.seed if seed is None else seed
    if run.method == "gem3d":
        return train_utils.build_module(lambda: GEM3D(run.model, rngs=nnx.Rngs(seed)))
    if run.method == "manigaussian":
        return train_utils.build_module(lambda: ManiGaussianBaseline(run.baseline, rngs=nnx.Rngs(seed)))
    raise ConfigError("method", run.method, "must be one of 'gem3d', 'manigaussian'")


def render_fn_for(run):
    from gem3d_jax import splat

    return functools.partial(splat.render, backend=run.splat.backend, tile_capacity=run.splat.tile_capacity)


def stage_sizes(run) -> tuple[int, ...]:
    return tuple(run.model.stage_sizes)


def make_optimizer(run) -> optax.GradientTransformation:
    return optax.adamw(run.train.lr, weight_decay=run.train.weight_decay)


def init_state(run, model=None):
    """(model, optimiser, graphdef, train state) of a fresh run; ``model``: an already built ``build_model(run)``."""
    model = build_model(run) if model is None else model
    opt = make_optimizer(run)
    graphdef, state = losses.init_train_state(model, opt)
    return model, opt, graphdef, state


def restore_model(workdir: str, step: int | None = None):
    """Rebuild (run config, model with trained parameters) from a pretraining run directory.

    Uses ``export/params.npz`` (parameters only) when present, else the latest orbax checkpoint. A directory of
    another kind, or without config.json, raises DataError / MissingDataError (``gem3d_jax.rundir``).
    """
    run = rundir.read_run(workdir, "pretrain")
    model, opt, graphdef, state = init_state(run)
    export = os.path.join(workdir, "export", "params.npz")
    if step is None and os.path.exists(export):
        params, _ = state_io.load_params_npz(export, state.params)
    else:
        with ckpt_lib.Checkpointer(workdir) as ck:
            state = state_io.restore_tree(ck, state, step)
        params = state.params
    model = nnx.merge(graphdef, params, state.rest)
    return run, model


def check_episodes(root: str, tasks) -> None:
    """MissingDataError naming the tasks of ``tasks`` that have no episode under ``root`` (``experiments/``
    collects them first)."""
    from envs import episodes as ep_lib

    missing = [t for t in tasks if not ep_lib.list_episodes(root, t)]
    if missing:
        raise MissingDataError(f"no episodes of {missing} under {root} (data.root); collect them with python -m "
                               f"experiments.collect, or let the CLI collect them (collect.auto)")


def _spec(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.Array) else x


def compile_ahead(first: Callable, later: Callable, pool: ThreadPoolExecutor, out: dict) -> Callable:
    """``first`` (a jitted step), whose first call also starts compiling ``later`` (a jitted step of the same
    signature) for the same argument shapes in ``pool``: ``out['later']`` is then the Future of its compiled form.

    XLA:CPU compiles one program on one core, so on a CPU the second phase's program (tiny pretraining's rendering
    step: ~24 s) compiles beside the first phase's compile and steps instead of after them. The arguments are passed
    as shapes only: the first call donates the state's buffers."""
    def call(*args):
        if "later" not in out:
            specs = jax.tree.map(_spec, args)
            out["later"] = pool.submit(lambda: later.lower(*specs).compile())
        return first(*args)

    return call


def train(run: PretrainRun, *, progress: bool = True, stop_after: int | None = None, model=None) -> dict:
    """Train (or resume) the run in ``run.workdir`` on the episodes under ``run.data.root`` (collected beforehand:
    ``experiments/`` collects missing ones). ``stop_after``: return after this many steps of this call (tests use it
    to simulate an interruption). ``model``: the freshly initialised ``build_model(run)`` when the caller built it
    already (the CLI builds it while it collects). Returns the summary of :func:`gem3d_jax.trainer.run`, its state
    replaced by ``'model'``: the trained model (the CLI evaluates it without restoring it from disk)."""
    workdir = run.workdir
    ckpt_lib.check_config(workdir, run, ignore=ckpt_lib.RESUME_IGNORE)  # before anything is written
    check_episodes(run.data.root, run.data.tasks)
    os.makedirs(workdir, exist_ok=True)
    ckpt_lib.write_json_atomic(os.path.join(workdir, "config.json"), config_lib.to_dict(run))

    bounds = run.model.bounds_array()
    sizes = stage_sizes(run)
    table = data_lib.load_frames(run.data, max(sizes), bounds, split="train")
    dev = table.device_arrays()
    sup = jnp.asarray(data_lib.sup_view_indices(run.data.num_sup_views))
    choices = data_lib.input_view_choices(run.data.input_views)
    mesh = parallel.make_mesh(run.train.devices or None)
    T, B = run.train.steps, parallel.global_batch_size(run.train.batch_size, mesh)
    schedule = data_lib.frame_schedule(table.num_frames, T, B, run.train.repeats, run.train.seed)
    rng = np.random.default_rng(run.train.seed + 1)
    input_views = choices[rng.integers(0, len(choices), size=(T, B))]

    model, opt, graphdef, state = init_state(run, model)
    render_fn = render_fn_for(run)
    if mesh.devices.size > 1:
        render_fn = parallel.sharded_render(render_fn, mesh)
    if run.method == "gem3d":
        cfg, loss_fn, delta = run.model, losses.pretrain_loss, run.model.loss.render_delta
        use_views = run.data.num_sup_views > 0
    else:  # PretrainRun's validate() refuses num_sup_views 0 for the baseline (it trains by rendering)
        cfg, loss_fn, delta = run.baseline, baseline_loss, 0
        use_views = True
    steps: dict = {}
    ahead: dict = {}  # {'later': Future of the compiled rendering step}, started by the geometry step's first call
    pool = ThreadPoolExecutor(1, thread_name_prefix="compile-ahead")

    def jitted(render: bool):
        raw = losses.make_train_step(graphdef, opt, cfg, render_fn, render, loss_fn=loss_fn, jit=False)
        return parallel.shard_step(raw, mesh, compiler_options=train_utils.compiler_options(run.train))

    def step_for(step: int):
        render = use_views and step >= delta  # geometry only for the first render_delta steps
        if render and "later" in ahead:
            steps[True] = ahead.pop("later").result()  # compiled beside the geometry phase (errors surface here)
        if render not in steps:
            steps[render] = jitted(render)
            if not render and use_views and delta < T and stop_after is None:
                steps[render] = compile_ahead(steps[render], jitted(True), pool, ahead)
        return steps[render]

    @functools.partial(jax.jit, compiler_options=train_utils.compiler_options(run.train))
    def get_batch(frame_ids, in_views):
        b = data_lib.make_batch(dev, frame_ids, in_views, sup, bounds)
        return data_lib.split_gt(b, sizes)

    def batch_for(step: int):
        b = get_batch(jnp.asarray(schedule[step]), jnp.asarray(input_views[step]))
        return parallel.put_batch(b, mesh), schedule[step]

    def scenes_of(frames):
        return [f"{table.tasks[f]}:{os.path.basename(table.paths[f])}#{int(table.slots[f])}"
                for f in np.atleast_1d(frames)]

    def validate(batch, step):
        losses.validate_batch(batch, cfg if run.method == "gem3d" else run.model, use_render=use_views and step >= delta)

    def postfix(row):
        key = "rec" if "rec" in row else "mse"
        return {"loss": f"{row['loss']:.4g}", key: f"{row[key]:.4g}"}

    if progress and mesh.devices.size > 1:
        print(parallel.describe(mesh, run.train.batch_size), flush=True)
    save = set(range(run.train.ckpt_every, T + 1, run.train.ckpt_every)) | {T}
    try:
        out = trainer.run(workdir=workdir, state=state, mesh=mesh, total_steps=T, step_for=step_for,
                          batch_for=batch_for, key=parallel.put_replicated(jax.random.key(run.train.seed), mesh),
                          save_steps=save, log_every=run.train.log_every, scenes_of=scenes_of, validate=validate,
                          postfix=postfix, desc=f"pretrain {run.method}", progress=progress, stop_after=stop_after)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    state = out.pop("state")
    export = os.path.join(workdir, "export", "params.npz")
    if int(state.step) == T and not os.path.exists(export):
        state_io.save_params_npz(export, state.params, {"method": run.method, "step": T})
    out["model"] = nnx.merge(graphdef, state.params, state.rest)
    return out
