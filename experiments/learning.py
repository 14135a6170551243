"""How fast does the policy learn? Train a policy over several seeds, then measure its open-loop keyframe fit at evenly
spaced checkpoints, on its training transitions and on held-out episodes (unseen layouts).

    python -m experiments.learning --task meat_on_grill --steps 600 --evals 4 --seeds 0,1,2 --name tiny_base
    python -m experiments.learning --task phone_on_base --policy.distill none --name tiny_peract
    python -m experiments.learning --plot results/policy_learning.png runs/learning/tiny_base runs/learning/x

Every remaining argument is a config override of the policy run (``--policy.lr 3e-3``). Per seed the run lives in
``runs/learning/<name>/seed<k>`` (resumable: a finished seed is not retrained); the rows (one per checkpoint and
seed: step, train fit, held-out fit, chain-only fit) go to ``runs/learning/<name>/fit.json`` and a markdown table is
printed. Held-out episodes are collected once per task with collection seed 1 (the training demonstrations use seed
0, evaluation episodes seed 1000) into ``<data.root>_heldout``. ``--plot OUT.png DIR...`` draws, for each run
directory, the per-head losses, label probabilities, gradient norms per module (from metrics.jsonl) and the fit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from experiments._cli import HelpFormatter
from gem3d_jax.errors import ConfigError, cli

HELDOUT_SEED = 1


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--name", default=None, help="run name under runs/learning/ (default: task + distill)")
    p.add_argument("--steps", type=int, default=600, help="training steps")
    p.add_argument("--evals", type=int, default=4, help="checkpoints evaluated (evenly spaced, the last at --steps)")
    p.add_argument("--seeds", default="0", help="comma list of training seeds")
    p.add_argument("--heldout", type=int, default=6, help="held-out episodes for the open-loop fit (0 = none)")
    p.add_argument("--plot", nargs="+", default=None, metavar=("OUT.png", "DIR"),
                   help="plot the curves of run directories instead of training")
    return p.parse_known_args(argv)


def heldout_data(run, episodes: int):
    """A data config over ``episodes`` held-out episodes of the run's tasks (collected with seed 1 if missing)."""
    from envs import episodes as ep_lib
    from envs.collect import collect

    from experiments.prepare import check_expert_versions

    root = run.data.root.rstrip("/") + "_heldout"
    check_expert_versions(root, run.data.tasks)
    for t in run.data.tasks:
        if len(ep_lib.list_episodes(root, t)) < episodes:
            st = collect(t, episodes, root, views="front", height=run.collect.height, width=run.collect.width,
                         batch_size=min(run.collect.batch_size, episodes), seed=HELDOUT_SEED)
            print(st.summary(), flush=True)
    return dataclasses.replace(run.data, root=root, max_episodes=episodes)


def train_and_fit(run, seeds, steps: int, evals: int, heldout: int, out_dir: str) -> list[dict]:
    from experiments import prepare
    from gem3d_jax import checkpoint as ckpt_lib
    from gem3d_jax.policy import train as train_lib
    from gem3d_jax.policy.agent import Agent
    from gem3d_jax.policy.fit import keyframe_fit

    fracs = tuple(round((i + 1) / evals, 6) for i in range(evals))
    rows = []
    hold = None
    for seed in seeds:
        r = dataclasses.replace(
            run, workdir=os.path.join(out_dir, f"seed{seed}"),
            train=dataclasses.replace(run.train, steps=steps, seed=seed, save_fractions=fracs),
            policy=run.policy.replace(total_steps=steps))
        r = prepare.policy_run(r)
        s = train_lib.train(r)
        print(f"seed {seed}: {s['steps']} steps in {s['wall_s']:.0f} s", flush=True)
        if heldout and hold is None:
            hold = heldout_data(r, heldout)
        for step in Agent.checkpoint_steps(r.workdir):
            agent = Agent.load(r.workdir, step)
            tr = keyframe_fit(agent)
            row = dict(seed=seed, step=step, wall_s=s["wall_s"], **{f"train_{k}": v for k, v in tr.items()
                                                                     if k != "step"})
            if hold is not None:
                ho = keyframe_fit(agent, hold)
                row.update({f"heldout_{k}": v for k, v in ho.items() if k != "step"})
            rows.append(row)
            print(json.dumps(row), flush=True)
    ckpt_lib.write_json_atomic(os.path.join(out_dir, "fit.json"), rows)
    return rows


def table(rows: list[dict]) -> str:
    hdr = ("| seed | step | train both | train trans | train rot | train p(label voxel) | held-out both | "
           "held-out trans | held-out rot | held-out chain both |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    pct = lambda r, k: f"{100 * r[k]:.0f}%" if k in r else "-"  # noqa: E731
    for r in rows:
        lines.append(f"| {r['seed']} | {r['step']} | {pct(r, 'train_both')} | {pct(r, 'train_trans')} | "
                     f"{pct(r, 'train_rot')} | {r['train_p_trans']:.3f} | {pct(r, 'heldout_both')} | "
                     f"{pct(r, 'heldout_trans')} | {pct(r, 'heldout_rot')} | {pct(r, 'heldout_chain_both')} |")
    return "\n".join(lines)


def plot(out: str, dirs: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from gem3d_jax.train_utils import read_metrics

    panels = [("loss_trans", "translation CE"), ("loss_rot", "rotation CE (3 axes)"), ("p_trans", "p(label voxel)"),
              ("gnorm", "grad norm per module"), ("fit", "train 'both' fit (o) / held-out (x)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.4))
    for ci, d in enumerate(dirs):
        col = f"C{ci % 10}"
        name = os.path.basename(d.rstrip("/"))
        seeds = sorted(x for x in os.listdir(d) if x.startswith("seed")) if os.path.isdir(d) else []
        for si, sd in enumerate(seeds):
            mpath = os.path.join(d, sd, "metrics.jsonl")
            if not os.path.exists(mpath):
                continue
            m = read_metrics(mpath)
            st = np.array([r["step"] for r in m])
            for ax, (k, _) in zip(axes[:3], panels[:3]):
                if k in m[0]:
                    ax.plot(st, [r[k] for r in m], col, alpha=0.8, lw=1, label=name if si == 0 else None)
            if si == 0:
                gk = sorted(k for k in m[0] if k.startswith("gnorm/") and "." not in k)
                for j, k in enumerate(gk):
                    axes[3].plot(st, [r[k] for r in m], col, ls=["-", "--", ":", "-."][j % 4], lw=1,
                                 label=f"{name}: {k[6:]}")
        fp = os.path.join(d, "fit.json")
        if os.path.exists(fp):
            rows = json.load(open(fp))
            axes[4].plot([r["step"] for r in rows], [r["train_both"] for r in rows], col + "o", ms=4, label=name)
            if "heldout_both" in rows[0]:
                axes[4].plot([r["step"] for r in rows], [r["heldout_both"] for r in rows], col + "x", ms=5)
    for ax, (k, title) in zip(axes, panels):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[2].set_yscale("log")
    axes[3].set_yscale("log")
    axes[4].set_ylim(0, 1)
    axes[4].axhline(0.8, color="k", lw=0.5, ls="--")
    axes[0].legend(fontsize=6)
    axes[3].legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    print(f"wrote {out}")


@cli
def main(argv=None) -> int:
    args, rest = _parse(sys.argv[1:] if argv is None else argv)
    if args.plot:
        if len(args.plot) < 2:
            raise ConfigError("--plot", args.plot, "must give OUT.png and at least one run directory")
        plot(args.plot[0], args.plot[1:])
        return 0
    from envs.rollout import enable_compilation_cache
    from experiments.policy import parse as policy_parse

    for flag, v, lo in (("--steps", args.steps, 1), ("--evals", args.evals, 1), ("--heldout", args.heldout, 0)):
        if v < lo:
            raise ConfigError(flag, v, f"must be an int >= {lo}")
    if args.evals > args.steps:
        raise ConfigError("--evals", args.evals, f"must be <= --steps={args.steps} (one checkpoint per evaluation)")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise ConfigError("--seeds", args.seeds, "must be a comma list of ints") from None
    if not seeds or min(seeds) < 0:
        raise ConfigError("--seeds", args.seeds, "must list at least one seed, each >= 0")
    _, run = policy_parse(rest)
    enable_compilation_cache()
    name = args.name or f"{'-'.join(run.data.tasks)}_{run.policy.distill}"
    out_dir = os.path.join("runs", "learning", name)
    os.makedirs(out_dir, exist_ok=True)
    rows = train_and_fit(run, seeds, args.steps, args.evals, args.heldout, out_dir)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
