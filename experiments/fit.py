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
    p.add_argument("--per-keyframe", action="store_true",
                   help="also a table per keyframe k of the demonstrations' chain: translation and each rotation "
                        "axis's fit (where a task's misses are)")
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
    from gem3d_jax.policy.fit import keyframe_fit

    rows, per_k = [], []
    for s in steps:
        r = keyframe_fit(Agent.load(args.checkpoint, s), per_transition=args.per_keyframe)
        if args.per_keyframe:
            per_k.append((r["step"], per_keyframe_table(r.pop("rows"))))
            print("\n".join(per_k[-1][1]), flush=True)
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
        for st, tab in per_k:
            lines += ["", f"Per keyframe of the demonstrations' chain, step {st}:", ""] + tab
        lines += ["", "Command:", "", "    python -m experiments.fit " + " ".join(sys.argv[1:] if argv is None else argv)]
        ckpt_lib.write_text_atomic(args.out, "\n".join(lines) + "\n")
        ckpt_lib.write_json_atomic(os.path.splitext(args.out)[0] + ".json", rows)
    return 0


def per_keyframe_table(rows: list) -> list:
    """Markdown lines: per keyframe k (the k-th transition of each demonstration's keyframe chain, by observation
    frame), how many transitions, and the fraction whose translation is within 1 voxel, whose rotation bin is within
    +-1 on each Euler axis (x, y, z) and on all three, and whose gripper state is right. ``rows``: keyframe_fit's
    per-transition rows; the demo-augmentation transitions (intermediate observation frames) are left out."""
    import collections

    chains = collections.defaultdict(list)
    for r in rows:
        if r["chain"]:  # o_0 or a keyframe -> the next keyframe: what a closed loop sees
            chains[(r["task"], r["episode"])].append(r)
    by_k = collections.defaultdict(list)
    for ep in chains.values():
        for k, r in enumerate(sorted(ep, key=lambda r: r["obs_frame"])):
            by_k[k].append(r)
    pct = lambda xs: f"{100 * sum(xs) / len(xs):.0f}%"  # noqa: E731
    lines = ["| keyframe k | n | trans within 1 voxel | rot x +-1 | rot y +-1 | rot z +-1 | rot all | gripper |",
             "|---|---|---|---|---|---|---|---|"]
    for k in sorted(by_k):
        rs = by_k[k]
        lines.append(f"| {k} | {len(rs)} | {pct([r['trans_err'] <= 1 for r in rs])} | "
                     + " | ".join(pct([r["rot_err_axes"][a] <= 1 for r in rs]) for a in range(3))
                     + f" | {pct([r['rot_err'] <= 1 for r in rs])} | {pct([r['grip_ok'] for r in rs])} |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
