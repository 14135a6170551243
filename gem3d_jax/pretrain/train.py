"""The pretraining loop: GEM3D (or the ManiGaussian-style baseline) on collected multi-view episodes.

One jit-compiled train step per phase (geometry only for the first ``render_delta`` steps, then geometry +
rendering), orbax checkpoints with the config beside them, resume with identical subsequent losses (data order,
views and keys are pure functions of the seed and the step), metrics as JSONL, a progress bar with loss and rate,
and a NaN guard that stops naming the step, the scene and the last good checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import config as config_lib
from gem3d_jax import parallel, state_io, train_utils
from gem3d_jax.progress import progress_bar
from gem3d_jax.pretrain import data as data_lib
from gem3d_jax.pretrain import losses
from gem3d_jax.pretrain.baseline import ManiGaussianBaseline, baseline_loss
from gem3d_jax.pretrain.model import GEM3D


def build_model(run, seed: int | None = None):
    """The run's model (GEM3D or the baseline), freshly initialised."""
    rngs = nnx.Rngs(run.train.seed if seed is None else seed)
    if run.method == "gem3d":
        return GEM3D(run.model, rngs=rngs)
    if run.method == "manigaussian":
        return ManiGaussianBaseline(run.baseline, rngs=rngs)
    raise ValueError(f"unknown pretraining method {run.method!r}; choose 'gem3d' or 'manigaussian'")


def render_fn_for(run):
    from gem3d_jax import splat

    return functools.partial(splat.render, backend=run.splat.backend, tile_capacity=run.splat.tile_capacity)


def stage_sizes(run) -> tuple[int, ...]:
    return tuple(run.model.stage_sizes)


def ensure_data(run, progress: bool = True) -> None:
    """Collect the run's pretraining episodes if its data folder lacks them (and collection is allowed)."""
    from envs import episodes as ep_lib

    missing = [t for t in run.data.tasks if not ep_lib.list_episodes(run.data.root, t)]
    if not missing:
        return
    if not run.collect.auto:
        raise FileNotFoundError(f"no episodes for {missing} under {run.data.root} and --collect.auto is off")
    from envs.collect import collect

    for t in missing:
        st = collect(t, run.collect.episodes, run.data.root, views="surround8", height=run.collect.height,
                     width=run.collect.width, batch_size=run.collect.batch_size, seed=run.collect.seed,
                     progress=progress)
        print(st.summary(), flush=True)


def make_optimizer(run) -> optax.GradientTransformation:
    return optax.adamw(run.train.lr, weight_decay=run.train.weight_decay)


def init_state(run):
    model = build_model(run)
    opt = make_optimizer(run)
    graphdef, state = losses.init_train_state(model, opt)
    return model, opt, graphdef, state


def restore_model(workdir: str, step: int | None = None):
    """Rebuild (run config, model with trained parameters) from a pretraining run directory.

    Uses ``export/params.npz`` (parameters only) when present, else the latest orbax checkpoint.
    """
    from experiments.configs import PretrainRun

    d = ckpt_lib.read_config_dict(workdir)
    if d is None:
        raise FileNotFoundError(f"{workdir} holds no config.json: not a pretraining run directory")
    run = config_lib.from_dict(PretrainRun, d)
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


def train(run, *, progress: bool = True, stop_after: int | None = None) -> dict:
    """Train (or resume) the run in ``run.workdir``. ``stop_after``: return after this many steps of this call
    (tests use it to simulate an interruption). Returns a summary dict."""
    workdir = run.workdir
    os.makedirs(workdir, exist_ok=True)
    ckpt_lib.check_config(workdir, run, ignore=("workdir", "train.devices"))
    ensure_data(run, progress)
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

    model, opt, graphdef, state = init_state(run)
    ckptr = ckpt_lib.Checkpointer(workdir)
    start = 0
    if ckptr.latest_step() is not None:
        state = parallel.restore_on_mesh(ckptr, state, mesh)
        start = int(state.step)
    else:
        state = parallel.put_replicated(state, mesh)
    render_fn = render_fn_for(run)
    if mesh.devices.size > 1:
        render_fn = parallel.sharded_render(render_fn, mesh)
    if run.method == "gem3d":
        cfg, loss_fn, delta = run.model, losses.pretrain_loss, run.model.loss.render_delta
        use_views = run.data.num_sup_views > 0
    else:
        cfg, loss_fn, delta = run.baseline, baseline_loss, 0
        use_views = True
        if run.data.num_sup_views == 0:
            raise ValueError("the ManiGaussian-style baseline trains by rendering: data.num_sup_views must be > 0")
    steps = {}

    def step_fn(render: bool):
        if render not in steps:
            raw = losses.make_train_step(graphdef, opt, cfg, render_fn, render, loss_fn=loss_fn, jit=False)
            steps[render] = parallel.shard_step(raw, mesh, compiler_options=train_utils.compiler_options(run.train))
        return steps[render]

    @jax.jit
    def get_batch(frame_ids, in_views):
        b = data_lib.make_batch(dev, frame_ids, in_views, sup, bounds)
        return data_lib.split_gt(b, sizes)

    base_key = parallel.put_replicated(jax.random.key(run.train.seed), mesh)
    log = train_utils.MetricsLog(os.path.join(workdir, "metrics.jsonl"), resume_step=start if start else None)
    bar = progress_bar(total=T, initial=start, desc=f"pretrain {run.method}", unit="step", disable=not progress)
    if progress and mesh.devices.size > 1:
        print(parallel.describe(mesh, run.train.batch_size), flush=True)
    first = last = None
    pending = None
    last_ckpt = ckptr.latest_step()
    t0 = time.perf_counter()
    done = 0
    try:
        for step in range(start, T):
            ids = jnp.asarray(schedule[step])
            batch = parallel.put_batch(get_batch(ids, jnp.asarray(input_views[step])), mesh)
            if step == start:
                losses.validate_batch(jax.device_get(batch), cfg if run.method == "gem3d" else run.model,
                                      use_render=use_views and step >= delta)
            render = use_views and step >= delta
            state, metrics = step_fn(render)(state, batch, base_key)
            # Check the previous step's metrics (one-step lag keeps the device busy).
            if pending is not None:
                first, last = _report(pending, first, log, bar, workdir, last_ckpt, run)
            pending = (step, metrics, table, schedule[step])
            done += 1
            if (step + 1) % run.train.ckpt_every == 0 or step + 1 == T:
                first, last = _report(pending, first, log, bar, workdir, last_ckpt, run)
                pending = None
                state_io.save_tree(ckptr, step + 1, state)
                last_ckpt = step + 1
            if stop_after is not None and done >= stop_after:
                break
        if pending is not None:
            first, last = _report(pending, first, log, bar, workdir, last_ckpt, run)
    finally:
        bar.close()
        log.close()
    wall = time.perf_counter() - t0
    if int(state.step) == T:
        state_io.save_params_npz(os.path.join(workdir, "export", "params.npz"), state.params,
                                 {"method": run.method, "step": T})
    ckptr.close()
    return {"first": first, "last": last, "steps": int(state.step), "wall_s": wall, "workdir": workdir}


def _report(pending, first, log, bar, workdir, last_ckpt, run):
    step, metrics, table, frames = pending
    m = jax.device_get(metrics)
    scenes = [f"{table.tasks[f]}:{os.path.basename(table.paths[f])}#{int(table.slots[f])}" for f in np.atleast_1d(frames)]
    train_utils.check_finite({"loss": m["loss"]}, step, scenes, last_ckpt, workdir)
    if first is None:
        first = {k: float(v) for k, v in m.items() if np.ndim(v) == 0}
    last = {k: float(v) for k, v in m.items() if np.ndim(v) == 0}
    if step % run.train.log_every == 0 or step + 1 == run.train.steps:
        log.write(step, m)
        key = "rec" if "rec" in last else "mse"
        bar.set_postfix(loss=f"{last['loss']:.4g}", **{key: f"{last[key]:.4g}"})
    bar.update(1)
    return first, last
