"""The policy training loop (paper §3.2): keyframe transitions, one jit-compiled train step, the frozen teacher.

Teacher handling: methods that distill ('multi_step', 'single_step') or fine-tune the extractor
('pretrain_finetune') load the pretraining run directory ``run.teacher`` (``experiments/`` pretrains the preset's
own when none is given). The teacher must share D and the bounds with the policy (checked when it loads).
Checkpoints at 80% and at the end (the paper evaluates both and keeps the better), config.json, tokenizer.json and
teacher.json beside them; the loop (resume, metrics.jsonl, progress bar, NaN guard) is ``gem3d_jax.trainer.run``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np
from flax import nnx

from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import config as config_lib
from gem3d_jax import parallel, rundir, train_utils, trainer
from gem3d_jax.policy import data as data_lib
from gem3d_jax.policy import distill as distill_lib
from gem3d_jax.policy import train_step as ts_lib
from gem3d_jax.policy.config import PolicyRun
from gem3d_jax.policy.language import Tokenizer
from gem3d_jax.policy.model import PolicyModel


def make_tokenizer(cfg) -> Tokenizer:
    import envs

    return Tokenizer(envs.all_instructions(), max_len=cfg.max_lang_len)


def prepare_config(run):
    """The run with the policy's vocabulary size set from the instruction tokenizer (done before any check).

    The vocabulary is fixed when a run starts: a run directory that already holds ``tokenizer.json`` keeps it (a
    run started before tasks were added to the registry resumes with its own vocabulary and model shapes);
    otherwise it is built from every registered task's instructions (``envs.all_instructions``)."""
    path = os.path.join(run.workdir, "tokenizer.json")
    if os.path.exists(path):
        with open(path) as f:
            tok = Tokenizer.from_dict(json.load(f))
    else:
        tok = make_tokenizer(run.policy)
    if run.policy.vocab_size != tok.vocab_size:
        run = dataclasses.replace(run, policy=run.policy.replace(vocab_size=tok.vocab_size))
    return run, tok


def save_fraction_steps(run) -> list[int]:
    T = run.train.steps
    return sorted({max(1, int(round(f * T))) for f in run.train.save_fractions} | {T})


def load_teacher(teacher_dir: str, cfg):
    """(teacher run config, Extractor3D with trained parameters), checked against the policy config."""
    from gem3d_jax.pretrain import train as pre_train

    t_run, t_model = pre_train.restore_model(teacher_dir)
    ts_lib.check_teacher_config(t_run.model.extractor, cfg)
    return t_run, t_model.extractor


def build_policy(run, teacher_extractor=None, seed: int | None = None) -> PolicyModel:
    seed = run.train.seed if seed is None else seed
    ext = teacher_extractor if run.policy.distill == "pretrain_finetune" else None
    if ext is not None:  # the trained extractor goes in as it is (eagerly), not as constants of a compiled init
        return PolicyModel(run.policy, rngs=nnx.Rngs(seed), extractor=ext)
    return train_utils.build_module(lambda: PolicyModel(run.policy, rngs=nnx.Rngs(seed)))


def train(run: PolicyRun, *, progress: bool = True, stop_after: int | None = None) -> dict:
    """Train (or resume) the policy run in ``run.workdir``. Its demonstrations must exist under ``run.data.root``
    and, for the methods that need one, ``run.teacher`` must name a pretraining run (``experiments/`` collects and
    pretrains what is missing). Returns the summary of :func:`gem3d_jax.trainer.run` (without the state) plus
    ``transitions``."""
    from gem3d_jax.pretrain.train import check_episodes

    run, tok = prepare_config(run)
    cfg = run.policy
    workdir = run.workdir
    # before anything is written: the directory's kind and config, the teacher (a pretraining run matching the
    # policy) and the demonstrations
    ckpt_lib.check_config(workdir, run, ignore=ckpt_lib.RESUME_IGNORE)
    needs_teacher = rundir.teacher_of(run) is not None
    check_episodes(run.data.root, run.data.tasks)
    os.makedirs(workdir, exist_ok=True)
    ckpt_lib.write_json_atomic(os.path.join(workdir, "config.json"), config_lib.to_dict(run))
    ckpt_lib.write_json_atomic(os.path.join(workdir, "tokenizer.json"), tok.to_dict())

    extractor = None
    teacher = None
    if needs_teacher:
        t_run, extractor = load_teacher(run.teacher, cfg)
        ckpt_lib.write_json_atomic(os.path.join(workdir, "teacher.json"),
                                   {"dir": os.path.abspath(run.teacher), "config": config_lib.to_dict(t_run)})
        if cfg.uses_teacher:
            teacher = nnx.split(extractor)
    model = build_policy(run, extractor)
    graphdef, state = ts_lib.init_train_state(model, cfg)
    mesh = parallel.make_mesh(run.train.devices or None)
    step_fn = parallel.shard_policy_step(ts_lib.make_train_step(graphdef, cfg, teacher), mesh,
                                         compiler_options=train_utils.compiler_options(run.train))

    table = data_lib.load_transitions(run.data, tok, sup_views=cfg.aux != "none")
    dev = table.device_arrays()
    if teacher is not None and not cfg.augment and cfg.distill_voxels == 0:
        # no augmentation: each frame's teacher tokens are fixed, so the teacher runs once per frame, not per step
        # (not with distill_voxels: its full-resolution F of every frame would not fit a table)
        t0 = time.perf_counter()
        dev["frames"]["teacher"] = distill_lib.teacher_token_table(*teacher, dev["frames"], cfg.patch)
        if progress:
            print(f"teacher tokens of {table.frames['rgb'].shape[0]} frames cached in {time.perf_counter() - t0:.1f} s",
                  flush=True)
    N = table.num_transitions
    batch_fn = jax.jit(lambda ids: data_lib.make_batch(dev, ids, with_next=cfg.uses_teacher,
                                                       with_next_sup=cfg.aux == "manigaussian"),
                       compiler_options=train_utils.compiler_options(run.train))
    T, B = run.train.steps, parallel.global_batch_size(run.train.batch_size, mesh)
    data_key = jax.random.fold_in(jax.random.key(run.train.seed), 7)

    def batch_for(step: int):
        ids = data_lib.sample_ids(data_key, step, N, B)
        return parallel.put_batch(batch_fn(ids), mesh), ids

    out = trainer.run(
        workdir=workdir, state=state, mesh=mesh, total_steps=T, step_for=lambda step: step_fn, batch_for=batch_for,
        key=parallel.put_replicated(jax.random.key(run.train.seed), mesh), save_steps=save_fraction_steps(run),
        log_every=run.train.log_every, scenes_of=lambda ids: [table.info[int(i)]["episode"] for i in np.asarray(ids)],
        validate=lambda batch, step: ts_lib.validate_batch(batch, cfg),
        postfix=lambda row: {"loss": f"{row['loss']:.3f}", "acc_t": f"{row.get('acc_trans_1vox', 0):.2f}"},
        desc=f"policy {cfg.distill}" + (f" + {cfg.aux}" if cfg.aux != "none" else ""), progress=progress,
        stop_after=stop_after)
    out.pop("state")
    return out | {"transitions": N}
