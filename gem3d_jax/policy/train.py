"""The policy training loop (paper §3.2): keyframe transitions, one jit-compiled train step, the frozen teacher.

Teacher handling: methods that distill ('multi_step', 'single_step') or fine-tune the extractor
('pretrain_finetune') load a pretraining run directory (``run.teacher``); with none given, the preset's own
pretraining run is used, trained first if it does not exist yet. The teacher must share D and the bounds with the
policy (checked when it loads). Checkpoints at 80% and at the end (the paper evaluates both and keeps the better),
config.json, tokenizer.json and teacher.json beside them; resumable; metrics.jsonl; progress bar.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import config as config_lib
from gem3d_jax import parallel, state_io, train_utils
from gem3d_jax.policy import data as data_lib
from gem3d_jax.policy import distill as distill_lib
from gem3d_jax.policy import train_step as ts_lib
from gem3d_jax.policy.language import Tokenizer
from gem3d_jax.policy.model import PolicyModel
from gem3d_jax.progress import progress_bar


def make_tokenizer(cfg) -> Tokenizer:
    import envs

    return Tokenizer(envs.all_instructions(), max_len=cfg.max_lang_len)


def prepare_config(run):
    """The run with the policy's vocabulary size set from the instruction tokenizer (done before any check)."""
    tok = make_tokenizer(run.policy)
    if run.policy.vocab_size != tok.vocab_size:
        run = dataclasses.replace(run, policy=run.policy.replace(vocab_size=tok.vocab_size))
    return run, tok


def save_fraction_steps(run) -> list[int]:
    T = run.train.steps
    return sorted({max(1, int(round(f * T))) for f in run.train.save_fractions} | {T})


def ensure_data(run, progress: bool = True) -> None:
    from envs import episodes as ep_lib
    from envs.collect import collect

    for t in run.data.tasks:
        if ep_lib.list_episodes(run.data.root, t):
            continue
        if not run.collect.auto:
            raise FileNotFoundError(f"no episodes of {t!r} under {run.data.root} and --collect.auto is off")
        st = collect(t, run.collect.episodes, run.data.root, views="front", height=run.collect.height,
                     width=run.collect.width, batch_size=run.collect.batch_size, seed=run.collect.seed,
                     progress=progress)
        print(st.summary(), flush=True)


def resolve_teacher(run, progress: bool = True) -> str:
    """The teacher run directory, pretraining the preset's teacher first when none exists."""
    if run.teacher:
        if not os.path.exists(os.path.join(run.teacher, "config.json")):
            raise FileNotFoundError(f"--teacher {run.teacher}: no pretraining run there (config.json missing)")
        return run.teacher
    from experiments import configs
    from gem3d_jax.pretrain import train as pre_train

    pre = configs.pretrain_preset(run.preset)
    if not os.path.exists(os.path.join(pre.workdir, "export", "params.npz")):
        print(f"no --teacher given: pretraining the {run.preset} teacher in {pre.workdir}", flush=True)
        pre_train.train(pre, progress=progress)
    return pre.workdir


def load_teacher(teacher_dir: str, cfg):
    """(teacher run config, Extractor3D with trained parameters), checked against the policy config."""
    from gem3d_jax.pretrain import train as pre_train

    t_run, t_model = pre_train.restore_model(teacher_dir)
    ts_lib.check_teacher_config(t_run.model.extractor, cfg)
    return t_run, t_model.extractor


def build_policy(run, teacher_extractor=None, seed: int | None = None) -> PolicyModel:
    rngs = nnx.Rngs(run.train.seed if seed is None else seed)
    ext = teacher_extractor if run.policy.distill == "pretrain_finetune" else None
    return PolicyModel(run.policy, rngs=rngs, extractor=ext)


def train(run, *, progress: bool = True, stop_after: int | None = None) -> dict:
    run, tok = prepare_config(run)
    cfg = run.policy
    workdir = run.workdir
    os.makedirs(workdir, exist_ok=True)
    needs_teacher = cfg.uses_teacher or cfg.distill == "pretrain_finetune"
    teacher_dir = resolve_teacher(run, progress) if needs_teacher else ""
    if needs_teacher and not run.teacher:
        run = dataclasses.replace(run, teacher=teacher_dir)
    ckpt_lib.check_config(workdir, run, ignore=("workdir", "train.devices"))
    ensure_data(run, progress)
    ckpt_lib.write_json_atomic(os.path.join(workdir, "config.json"), config_lib.to_dict(run))
    ckpt_lib.write_json_atomic(os.path.join(workdir, "tokenizer.json"), tok.to_dict())

    extractor = None
    teacher = None
    if needs_teacher:
        t_run, extractor = load_teacher(teacher_dir, cfg)
        ckpt_lib.write_json_atomic(os.path.join(workdir, "teacher.json"),
                                   {"dir": os.path.abspath(teacher_dir), "config": config_lib.to_dict(t_run)})
        if cfg.uses_teacher:
            teacher = nnx.split(extractor)
    model = build_policy(run, extractor)
    graphdef, state = ts_lib.init_train_state(model, cfg)
    mesh = parallel.make_mesh(run.train.devices or None)
    step_fn = parallel.shard_policy_step(ts_lib.make_train_step(graphdef, cfg, teacher), mesh)

    table = data_lib.load_transitions(run.data, tok)
    dev = table.device_arrays()
    if teacher is not None and not cfg.augment:
        # no augmentation: each frame's teacher tokens are fixed, so the teacher runs once per frame, not per step
        t0 = time.perf_counter()
        dev["frames"]["teacher"] = distill_lib.teacher_token_table(*teacher, dev["frames"], cfg.patch)
        if progress:
            print(f"teacher tokens of {table.frames['rgb'].shape[0]} frames cached in {time.perf_counter() - t0:.1f} s",
                  flush=True)
    N = table.num_transitions
    batch_fn = jax.jit(lambda ids: data_lib.make_batch(dev, ids, with_next=cfg.uses_teacher))

    keep = save_fraction_steps(run)
    ckptr = ckpt_lib.Checkpointer(workdir, keep_steps=keep)
    start = 0
    if ckptr.latest_step() is not None:
        state = parallel.restore_on_mesh(ckptr, state, mesh)
        start = int(state.step)
    else:
        state = parallel.put_replicated(state, mesh)
    T, B = run.train.steps, parallel.global_batch_size(run.train.batch_size, mesh)
    base_key = parallel.put_replicated(jax.random.key(run.train.seed), mesh)
    data_key = jax.random.fold_in(jax.random.key(run.train.seed), 7)
    log = train_utils.MetricsLog(os.path.join(workdir, "metrics.jsonl"), resume_step=start if start else None)
    bar = progress_bar(total=T, initial=start, desc=f"policy {cfg.distill}", unit="step", disable=not progress)
    first = last = None
    last_ckpt = ckptr.latest_step()
    t0 = time.perf_counter()
    done = 0
    try:
        for step in range(start, T):
            ids = data_lib.sample_ids(data_key, step, N, B)
            batch = parallel.put_batch(batch_fn(ids), mesh)
            if step == start:
                ts_lib.validate_batch(jax.device_get(batch), cfg)
            state, metrics = step_fn(state, batch, base_key)
            done += 1
            if step % run.train.log_every == 0 or (step + 1) in keep:
                m = jax.device_get(metrics)
                scenes = [table.info[int(i)]["episode"] for i in np.asarray(ids)]
                train_utils.check_finite({"loss": m["loss"]}, step, scenes, last_ckpt, workdir)
                row = {k: float(v) for k, v in m.items() if np.ndim(v) == 0}
                first = first or row
                last = row
                log.write(step, m)
                bar.set_postfix(loss=f"{row['loss']:.3f}", acc_t=f"{row.get('acc_trans_1vox', 0):.2f}")
            bar.update(1)
            if (step + 1) in keep:
                state_io.save_tree(ckptr, step + 1, state)
                last_ckpt = step + 1
            if stop_after is not None and done >= stop_after:
                break
    finally:
        bar.close()
        log.close()
        ckptr.close()
    return {"first": first, "last": last, "steps": int(state.step), "wall_s": time.perf_counter() - t0,
            "workdir": workdir, "transitions": N}
