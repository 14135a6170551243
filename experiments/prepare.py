"""What a run needs before the library trains it: its episodes (collected when missing) and, for the policy methods
that use one, a teacher (the preset's own pretraining run, trained when missing). The library's ``train`` functions
never collect or pretrain on their own; the CLIs call these first. Each first checks what it was given (the run
directory's kind and config, a given teacher against the policy) so that a refused run writes and compiles nothing.
"""

from __future__ import annotations

import dataclasses
import os


def _collect_missing(tasks, root: str, collect_cfg, views: str, progress: bool) -> None:
    from envs import episodes as ep_lib

    missing = [t for t in tasks if not ep_lib.list_episodes(root, t)]
    if not missing:
        return
    if not collect_cfg.auto:
        from gem3d_jax.errors import MissingDataError

        raise MissingDataError(f"no episodes of {missing} under {root} (data.root) and collect.auto is off")
    from envs.collect import collect

    for t in missing:
        st = collect(t, collect_cfg.episodes, root, views=views, height=collect_cfg.height, width=collect_cfg.width,
                     batch_size=collect_cfg.batch_size, seed=collect_cfg.seed, progress=progress)
        print(st.summary(), flush=True)


def check_workdir(run) -> None:
    """ConfigMismatchError if ``run.workdir`` holds a run of another kind or config (nothing is written)."""
    from gem3d_jax import checkpoint as ckpt_lib

    ckpt_lib.check_config(run.workdir, run, ignore=ckpt_lib.RESUME_IGNORE)


def pretrain_data(run, progress: bool = True) -> None:
    """Collect the pretraining run's surround-8 episodes of every task whose folder is empty (after checking the
    run's directory)."""
    check_workdir(run)
    _collect_missing(run.data.tasks, run.data.root, run.collect, "surround8", progress)


def policy_data(run, progress: bool = True) -> None:
    """Collect the policy run's demonstrations of every task whose folder is empty: front view only, or, for the
    joint 3D baselines (``policy.aux`` set), the surround8 rig whose front view is the observation and whose 8 ring
    views supervise the branch (the same env seeds, so the same episodes)."""
    views = "front" if run.policy.aux == "none" else "surround8"
    _collect_missing(run.data.tasks, run.data.root, run.collect, views, progress)


def teacher(run, progress: bool = True):
    """The policy run with ``teacher`` set: the given one (checked), or the preset's own pretraining run, pretrained
    first if it has not finished (no ``export/params.npz``). Runs whose method needs no teacher come back unchanged."""
    from gem3d_jax import rundir

    cfg = run.policy
    if not (cfg.uses_teacher or cfg.distill == "pretrain_finetune"):
        return run
    if run.teacher:
        rundir.teacher_of(run)  # a pretraining run with trained parameters, matching the policy (D, bounds, width)
        return run
    from experiments import configs
    from gem3d_jax.policy.config import validate
    from gem3d_jax.pretrain import train as pre_train

    pre = configs.pretrain_preset(run.preset)
    validate(dataclasses.replace(run, teacher=pre.workdir), pre)  # it must match the policy before it is pretrained
    if not os.path.exists(os.path.join(pre.workdir, "export", "params.npz")):
        print(f"no --teacher given: pretraining the {run.preset} teacher in {pre.workdir}", flush=True)
        pretrain_data(pre, progress)
        pre_train.train(pre, progress=progress)
    return dataclasses.replace(run, teacher=pre.workdir)


def policy_run(run, progress: bool = True):
    """Everything a policy run needs: its teacher (see :func:`teacher`) and its demonstrations. Returns the run."""
    check_workdir(run)
    run = teacher(run, progress)
    policy_data(run, progress)
    return run
