"""Does a policy learn its labels? Training-keyframe fit at every saved checkpoint of a policy run.

    python -m experiments.fit --checkpoint runs/policy_tiny
    python -m experiments.fit --checkpoint runs/policy_long --out results/policy_fit_tiny.md

For each checkpoint: the fraction of the run's training keyframes whose translation argmax lies within 1 voxel of the
label, whose three rotation bins lie within +-1 bin, both (issue #6 asks >= 80%), the gripper accuracy, and the
rotation label prior (what predicting the most common rotation would score). See gem3d_jax/policy/fit.py.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments._cli import HelpFormatter
from gem3d_jax.errors import ConfigError, MissingDataError, cli


@cli
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--checkpoint", required=True, help="policy run directory")
    p.add_argument("--steps", default=None, help="comma list of checkpoint steps (default: every saved one)")
    p.add_argument("--out", default=None, help="write a markdown table here (and the rows as .json beside it)")
    args = p.parse_args(argv)
    from gem3d_jax import checkpoint as ckpt_lib
    from gem3d_jax import rundir

    rundir.read_run(args.checkpoint, "policy")  # MissingDataError / DataError naming the folder and what it is
    if not os.path.isdir(os.path.join(args.checkpoint, "ckpt")):
        raise MissingDataError(f"--checkpoint {args.checkpoint}: no checkpoint saved yet (no ckpt/ folder)")
    with ckpt_lib.Checkpointer(args.checkpoint) as ck:
        saved = ck.all_steps()
    try:
        steps = [int(s) for s in args.steps.split(",") if s.strip()] if args.steps else saved
    except ValueError:
        raise ConfigError("--steps", args.steps, "must be a comma list of checkpoint steps") from None
    bad = [s for s in steps if s not in saved]
    if bad:
        raise ConfigError("--steps", bad, f"must be saved steps: {args.checkpoint} has checkpoints at {saved}")
    from gem3d_jax.policy.agent import Agent
    from gem3d_jax.policy.fit import training_fit

    rows = []
    for s in steps:
        r = training_fit(Agent.load(args.checkpoint, s))
        rows.append(r)
        print(json.dumps(r), flush=True)
    if args.out:
        cfg = ckpt_lib.read_config_dict(args.checkpoint) or {}
        lines = [f"# Training-keyframe fit: {args.checkpoint}", "",
                 f"preset {cfg.get('preset')}, tasks {cfg.get('data', {}).get('tasks')}, "
                 f"{cfg.get('data', {}).get('max_episodes')} episodes per task, batch {cfg.get('train', {}).get('batch_size')}, "
                 f"lr {cfg.get('policy', {}).get('lr')}, distill {cfg.get('policy', {}).get('distill')}, "
                 f"augment {cfg.get('policy', {}).get('augment')}", "",
                 "| step | keyframes | trans within 1 voxel | rot within +-1 bin | both | gripper | rot prior |",
                 "|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['step']} | {r['n']} | {100 * r['trans']:.0f}% | {100 * r['rot']:.0f}% | "
                         f"{100 * r['both']:.0f}% | {100 * r['grip']:.0f}% | {100 * r['prior_rot']:.0f}% |")
        lines += ["", "Command:", "", "    python -m experiments.fit " + " ".join(sys.argv[1:] if argv is None else argv)]
        ckpt_lib.write_text_atomic(args.out, "\n".join(lines) + "\n")
        ckpt_lib.write_json_atomic(os.path.splitext(args.out)[0] + ".json", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
