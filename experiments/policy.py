"""Train a GEM3D policy (PerceiverIO latent dynamics + multi-step distillation) from demonstrations, then evaluate.

    python -m experiments.policy --task meat_on_grill                    # tiny preset: CPU, ~3 minutes
    python -m experiments.policy --tasks phone_on_base,meat_on_grill,turn_tap --preset default
    python -m experiments.policy --task turn_tap --policy.distill none    # PerAct-style baseline
    python -m experiments.policy --task turn_tap --teacher runs/pretrain_default --train.steps 5000
    python -m experiments.policy --task turn_tap --policy.aux gnfactor      # GNFactor (joint NeRF branch)
    python -m experiments.policy --task turn_tap --policy.aux manigaussian  # ManiGaussian (joint Gaussians + dynamics)

--policy.aux manigaussian|gnfactor trains PerAct's policy with the joint 3D branch (no distillation) at the preset's
branch sizes (experiments/configs.py AUX_SIZES), on surround8 demonstrations collected from the same env seeds as the
front-view ones (their front view is the observation, the 8 ring views supervise the branch).

With no --teacher the preset's pretraining run is used (and trained first if missing); missing demonstrations are
collected. Writes checkpoints at 80% and 100% of training, config.json, tokenizer.json, metrics.jsonl, and
eval.json (success on a few episodes of the train view) to --workdir.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from experiments._cli import OVERRIDES_EPILOG, HelpFormatter, TASK_NAMES
from experiments.configs import PRESETS
from gem3d_jax.errors import cli


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter, epilog=OVERRIDES_EPILOG)
    p.add_argument("--task", default=None, help=f"one task ({TASK_NAMES}; None: meat_on_grill)")
    p.add_argument("--tasks", default=None, help="comma list: one multi-task policy")
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="sizes, data and schedule (experiments/configs.py)")
    p.add_argument("--workdir", default=None, help="run directory (None: the preset's)")
    p.add_argument("--teacher", default=None, help="pretraining run directory of the teacher (None: the preset's, pretrained first when missing)")
    p.add_argument("--show-config", action="store_true", help="print every config flag with its value and exit")
    p.add_argument("--no-eval", action="store_true", help="skip the closed-loop evaluation after training")
    args, rest = p.parse_known_args(argv)
    from experiments import configs
    from gem3d_jax import config as config_lib

    run = configs.policy_preset(args.preset)
    tasks = args.tasks or args.task or "meat_on_grill"
    tasks = tuple(t.strip() for t in tasks.split(",") if t.strip())
    from envs.tasks import task_class

    for t in tasks:
        task_class(t)  # an unknown task: UnknownNameError listing the tasks, before any work
    run = dataclasses.replace(run, data=dataclasses.replace(run.data, tasks=tasks))
    aux = _aux_override(rest)
    if aux is not None and aux != "none":  # the preset's branch sizes and surround-view data first; flags win after
        run = configs.policy_aux(run, aux)
    run = config_lib.apply_overrides(run, rest)
    if args.teacher:
        run = dataclasses.replace(run, teacher=args.teacher)
    if args.workdir:
        run = dataclasses.replace(run, workdir=args.workdir)
    elif run.workdir == configs.policy_preset(args.preset).workdir:
        suffix = run.policy.distill if run.policy.aux == "none" else run.policy.aux
        run = dataclasses.replace(run, workdir=f"{run.workdir}_{'-'.join(tasks)}_{suffix}")
    return args, run


def _aux_override(rest: list) -> str | None:
    """The value of ``--policy.aux`` among the override flags (None if absent)."""
    for i, tok in enumerate(rest):
        if tok.startswith("--policy.aux="):
            return tok.split("=", 1)[1]
        if tok == "--policy.aux" and i + 1 < len(rest):
            return rest[i + 1]
    return None


@cli
def main(argv=None) -> int:
    args, run = parse(sys.argv[1:] if argv is None else argv)  # a bad value stops here, before anything is written
    if args.show_config:
        from experiments._cli import config_flags

        print(config_flags(run))
        return 0
    from envs.rollout import enable_compilation_cache  # (after parsing: --help needs no jax)

    enable_compilation_cache()
    from experiments import prepare
    from gem3d_jax.policy import train as train_lib

    run = prepare.policy_run(run)
    summary = train_lib.train(run)
    if summary["already_finished"]:
        print(f"already trained ({summary['steps']} steps); workdir {run.workdir}", flush=True)
    else:
        l = summary["last"]
        nan = float("nan")
        print(f"trained {summary['done']} steps (to step {summary['steps']}) on {summary['transitions']} transitions "
              f"in {summary['wall_s']:.1f} s; on its last batch of {run.train.batch_size}: loss {l['loss']:.3f}, "
              f"translation within 1 voxel {l.get('acc_trans_1vox', nan):.2f}, rotation within 1 bin "
              f"{l.get('acc_rot', nan):.2f} (one batch's fit, not closed-loop success); "
              f"workdir {run.workdir}", flush=True)
    if not args.no_eval and run.eval.episodes > 0:
        from experiments.evaluate import evaluate_checkpoint
        from gem3d_jax.checkpoint import write_json_atomic

        rows = []
        for task in run.data.tasks:
            for shift in run.eval.shifts:
                r = evaluate_checkpoint(run.workdir, task, shift, episodes=run.eval.episodes,
                                        max_keyframes=run.eval.max_keyframes, batch_size=run.eval.batch_size,
                                        seed=run.eval.seed, strip=os.path.join(run.workdir, f"eval_{task}_{shift}.png"))
                rows.append(r)
                where = ("new layouts" if run.eval.seed != run.collect.seed else "the demonstrations' layouts")
                print(f"eval {task} shift={shift}: success {r['success']:.2f} (95% interval "
                      f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]) over {r['episodes']} episodes on {where} "
                      f"(env seed {run.eval.seed}; the demonstrations' is {run.collect.seed})", flush=True)
        write_json_atomic(os.path.join(run.workdir, "eval.json"), rows)
        if run.preset == "tiny":
            print(TINY_NOTE, flush=True)
    return 0


# What a user of the default preset should know about the success it just printed (issue: the entry point a newcomer
# runs); the figures are in results/policy_learning.md.
TINY_NOTE = ("note: the tiny preset checks the pipeline in minutes (12 demonstrations at 32x32, 600 steps): it "
             "succeeds on ~25% of new layouts (5-9 of 30 over training seeds 0-2). Policies that generalise: "
             "--preset tiny20 on a CPU (~1 h; 52% at the train view for PerAct on meat_on_grill) or --preset small "
             "on one GPU (minutes; 92%).")


if __name__ == "__main__":
    sys.exit(main())
