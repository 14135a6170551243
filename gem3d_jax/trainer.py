"""The one training loop and its state, shared by pretraining (``pretrain/train.py``) and the policy
(``policy/train.py``).

``TrainState`` is what every train step maps to a new one (and what a checkpoint holds). :func:`run` drives any such
step over a run directory:

* resume: the newest checkpoint that restores (a truncated or corrupt newest one is skipped with a warning naming it);
  data order, views and keys are pure functions of (seed, step), so a resumed run reproduces the uninterrupted one;
* ``metrics.jsonl``: one line per logged step; on resume from checkpoint N (the state after steps 0..N-1) the lines
  of steps >= N are dropped before the run goes on, so no step is logged twice or lost after any number of kills;
* a progress bar with rate and ETA;
* a finiteness check of every step's loss, one step behind (the device keeps working while the host checks), and
  always before a checkpoint is written: a NaN names the step, the scene(s) of its batch and the last good checkpoint;
* checkpoints at the given steps; ``stop_after`` returns early (tests use it to simulate an interruption).
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Any, Callable, Iterable

import jax
import numpy as np
from flax import struct

from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import parallel, state_io, train_utils
from gem3d_jax.progress import progress_bar

__all__ = ["TrainState", "restore_newest", "run"]


@struct.dataclass
class TrainState:
    """step () int32: steps done; params: nnx.State of the trained parameters; rest: nnx.State of every other variable
    (frozen weights, running statistics); opt_state: the optax state of ``params`` (the policy keeps it for the
    parameters raveled into one vector: AdamW is elementwise, so it is the same optimiser)."""

    step: jax.Array
    params: Any
    rest: Any
    opt_state: Any


def restore_newest(ckptr: ckpt_lib.Checkpointer, template: Any, mesh, *, set_aside: bool = False) -> Any | None:
    """The newest checkpoint of ``ckptr`` that restores into ``template`` (replicated on ``mesh``), or None if there
    is none. Each newer checkpoint that fails to restore is skipped with a RuntimeWarning naming it (with
    ``set_aside``, once an earlier one has restored, it is moved to ``<workdir>/ckpt_unreadable/`` so that the resumed
    run can write its step again); if none restores, CheckpointError names them and nothing is moved."""
    steps = ckptr.all_steps()
    failed: list[tuple[int, Exception]] = []
    for s in reversed(steps):
        try:
            state = parallel.restore_on_mesh(ckptr, template, mesh, s)
        except Exception as e:  # noqa: BLE001  (orbax raises many types for a damaged step)
            failed.append((s, e))
            continue
        for bad, e in failed:
            moved = f"; moved to {ckptr.set_aside(bad)}" if set_aside else ""
            warnings.warn(f"checkpoint step {bad} of {ckptr.workdir} does not restore ({type(e).__name__}: "
                          f"{str(e)[:200]}); resuming from step {s}{moved}", RuntimeWarning, stacklevel=2)
        return state
    if failed:
        s, e = failed[0]
        raise ckpt_lib.CheckpointError(f"no checkpoint of {ckptr.workdir} restores (steps {steps}); step {s}: "
                                       f"{type(e).__name__}: {str(e)[:300]}") from e
    return None


def run(*, workdir: str, state: TrainState, mesh, total_steps: int, step_for: Callable[[int], Callable],
        batch_for: Callable[[int], tuple[Any, Any]], key: jax.Array, save_steps: Iterable[int], log_every: int,
        scenes_of: Callable[[Any], list[str]] = lambda ctx: [], validate: Callable[[Any, int], None] | None = None,
        postfix: Callable[[dict], dict] | None = None, desc: str = "train", progress: bool = True,
        stop_after: int | None = None) -> dict:
    """Train ``state`` in ``workdir`` up to ``total_steps`` steps (resuming from its newest good checkpoint).

    step_for(step) -> the compiled step ``fn(state, batch, key) -> (state, metrics)`` to use at that step;
    batch_for(step) -> (batch placed on ``mesh``, ctx): ctx is what ``scenes_of(ctx)`` turns into the scene names a
    NaN report gives; validate(batch, step): checks the first batch of this call (host-side); key: the run's base key (each step folds
    in its own step). save_steps: the steps after which a checkpoint is written (``total_steps`` always is).
    postfix(row) -> the progress bar's fields. Returns dict(first, last (metric rows of the first / last step of
    this call, None if no step ran), steps (steps done in all), done (this call), wall_s, resumed_from,
    already_finished (True if the run had finished before this call)).
    """
    save = {int(s) for s in save_steps} | {int(total_steps)}
    os.makedirs(workdir, exist_ok=True)
    ckptr = ckpt_lib.Checkpointer(workdir, keep_steps=sorted(save))
    restored = restore_newest(ckptr, state, mesh, set_aside=True)
    state = restored if restored is not None else parallel.put_replicated(state, mesh)
    start = int(state.step)
    summary = dict(first=None, last=None, steps=start, done=0, wall_s=0.0, workdir=workdir,
                   resumed_from=start if restored is not None else None, already_finished=start >= total_steps)
    if start >= total_steps:
        ckptr.close()
        return summary | {"state": state}
    log = train_utils.MetricsLog(os.path.join(workdir, "metrics.jsonl"),
                                 resume_step=start if restored is not None else None)
    bar = progress_bar(total=total_steps, initial=start, desc=desc, unit="step", disable=not progress)
    last_ckpt = start if restored is not None else None
    first = last = pending = None
    t0 = time.perf_counter()
    done = 0

    def report(p):
        nonlocal first, last
        step, metrics, ctx = p
        m = jax.device_get(metrics)
        train_utils.check_finite({"loss": m["loss"]}, step, scenes_of(ctx), last_ckpt, workdir)
        row = {k: float(v) for k, v in m.items() if np.ndim(v) == 0}
        first = first or row
        last = row
        if step % log_every == 0 or step + 1 in save:
            log.write(step, m)
            if postfix is not None:
                bar.set_postfix(**postfix(row))
        bar.update(1)

    try:
        for step in range(start, total_steps):
            batch, ctx = batch_for(step)
            if step == start and validate is not None:
                validate(jax.device_get(batch), step)
            state, metrics = step_for(step)(state, batch, key)
            if pending is not None:
                report(pending)
            pending = (step, metrics, ctx)
            done += 1
            if step + 1 in save:  # never write a checkpoint after a non-finite step
                report(pending)
                pending = None
                state_io.save_tree(ckptr, step + 1, state)
                last_ckpt = step + 1
            if stop_after is not None and done >= stop_after:
                break
        if pending is not None:
            report(pending)
    finally:
        bar.close()
        log.close()
        ckptr.close()
    summary.update(first=first, last=last, steps=int(state.step), done=done, wall_s=time.perf_counter() - t0)
    return summary | {"state": state}
