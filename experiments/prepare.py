"""What a run needs before the library trains it: its episodes (collected when missing) and, for the policy methods
that use one, a teacher (the preset's own pretraining run, trained when missing). The library's ``train`` functions
never collect or pretrain on their own; the CLIs call these first.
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
        raise FileNotFoundError(f"no episodes of {missing} under {root} and --collect.auto is off")
    from envs.collect import collect

    for t in missing:
        st = collect(t, collect_cfg.episodes, root, views=views, height=collect_cfg.height, width=collect_cfg.width,
                     batch_size=collect_cfg.batch_size, seed=collect_cfg.seed, progress=progress)
        print(st.summary(), flush=True)


def pretrain_data(run, progress: bool = True) -> None:
    """Collect the pretraining run's surround-8 episodes of every task whose folder is empty."""
    _collect_missing(run.data.tasks, run.data.root, run.collect, "surround8", progress)


def policy_data(run, progress: bool = True) -> None:
    """Collect the policy run's front-view demonstrations of every task whose folder is empty."""
    _collect_missing(run.data.tasks, run.data.root, run.collect, "front", progress)


def teacher(run, progress: bool = True):
    """The policy run with ``teacher`` set: the given one (checked), or the preset's own pretraining run, pretrained
    first if it has not finished (no ``export/params.npz``). Runs whose method needs no teacher come back unchanged."""
    cfg = run.policy
    if not (cfg.uses_teacher or cfg.distill == "pretrain_finetune"):
        return run
    if run.teacher:
        if not os.path.exists(os.path.join(run.teacher, "config.json")):
            raise FileNotFoundError(f"--teacher {run.teacher}: no pretraining run there (config.json missing)")
        return run
    from experiments import configs
    from gem3d_jax.pretrain import train as pre_train

    pre = configs.pretrain_preset(run.preset)
    if not os.path.exists(os.path.join(pre.workdir, "export", "params.npz")):
        print(f"no --teacher given: pretraining the {run.preset} teacher in {pre.workdir}", flush=True)
        pretrain_data(pre, progress)
        pre_train.train(pre, progress=progress)
    return dataclasses.replace(run, teacher=pre.workdir)


def policy_run(run, progress: bool = True):
    """Everything a policy run needs: its teacher (see :func:`teacher`) and its demonstrations. Returns the run."""
    run = teacher(run, progress)
    policy_data(run, progress)
    return run
