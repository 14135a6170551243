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

    check_expert_versions(root, tasks)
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


def check_expert_versions(root: str, tasks) -> None:
    """DataError if the stored episodes of a task of ``tasks`` under ``root`` were collected by another version of
    its expert than this code's (``TaskEnv.expert_version``): reusing them would train on the old expert's actions.
    Reads the first and last file of each task (collections are whole: one version per folder)."""
    from envs import episodes as ep_lib
    from envs import tasks as task_lib
    from gem3d_jax.errors import DataError

    for t in tasks:
        paths = ep_lib.list_episodes(root, t)
        if not paths:
            continue
        want = task_lib.task_class(t).expert_version
        have = sorted({ep_lib.expert_version(p) for p in (paths[0], paths[-1])})
        if have != [want]:
            folder = os.path.join(root, t)
            raise DataError(f"the episodes in {folder} were collected by {t}'s expert version "
                            f"{'/'.join(map(str, have))}, and this code's expert is version {want} (its keyframes "
                            f"changed: envs/tasks, expert_version). Move {folder} away and rerun to collect them "
                            f"again (nothing is deleted for you).")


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


def _uses_teacher(cfg) -> bool:
    return cfg.uses_teacher or cfg.distill == "pretrain_finetune"


def _resolved(run):
    """The policy run as its training will write it, derived without writing anything: the teacher that
    :func:`teacher` would set (the preset's pretraining run when none is given) and the vocabulary size of its
    tokenizer. A rerun of a finished or killed run is compared with its config.json in this form (comparing the
    raw command line flagged the derived teacher and vocab_size as changes, so no policy run could be resumed
    through here)."""
    from gem3d_jax.policy import train as train_lib

    if _uses_teacher(run.policy) and not run.teacher:
        from experiments import configs

        run = dataclasses.replace(run, teacher=configs.pretrain_preset(run.preset).workdir)
    return train_lib.prepare_config(run)[0]


def teacher(run, progress: bool = True):
    """The policy run with ``teacher`` set: the given one (checked), or the preset's own pretraining run, pretrained
    first if it has not finished (no ``export/params.npz``). Runs whose method needs no teacher come back unchanged."""
    from gem3d_jax import rundir

    if not _uses_teacher(run.policy):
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
    check_workdir(_resolved(run))
    run = teacher(run, progress)
    policy_data(run, progress)
    return run
