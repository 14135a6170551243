"""Closed-loop view-shift evaluation of a trained policy (or the oracle / random agents).

    python -m experiments.evaluate --checkpoint runs/policy_tiny_meat_on_grill_multi_step --task meat_on_grill --shift moderate
    python -m experiments.evaluate --checkpoint DIR --task turn_tap --azimuth 45        # one exact angle
    python -m experiments.evaluate --checkpoint DIR --task turn_tap --sweep -90,-60,-30,0,30,60,90   # success vs azimuth plot
    python -m experiments.evaluate --agent oracle --task close_jar --D 32 --episodes 20

Prints the success rate with a 95% Wilson interval; --out writes JSON; --strip writes a frame strip PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def make_agent(kind: str, checkpoint: str | None, env, D: int, step: int | None = None):
    from envs import workspace
    from gem3d_jax.policy.agent import Agent, OracleAgent, RandomAgent

    if kind == "policy":
        if not checkpoint:
            raise ValueError("--checkpoint is required for --agent policy")
        return Agent.load(checkpoint, step)
    if kind == "oracle":
        return OracleAgent(env, workspace.bounds_array(), D)
    if kind == "random":
        return RandomAgent(workspace.bounds_array(), D)
    raise ValueError(f"unknown agent {kind!r}; choose policy, oracle or random")


def evaluate_checkpoint(checkpoint, task, shift="none", *, episodes=10, max_keyframes=25, batch_size=16, seed=1000,
                        step=None, agent="policy", D=32, height=None, width=None, strip=None, show=4) -> dict:
    import envs
    from gem3d_jax.evaluation import run_episodes, write_strip

    env = envs.load(task)
    ag = make_agent(agent, checkpoint, env, D, step)
    if height is None:
        height = width = _image_size(checkpoint) if agent == "policy" else 64
    shift_v = float(shift) if _is_number(shift) else shift
    r = run_episodes(env, ag, task=task, instruction_of=env.instruction, num_episodes=episodes, shift=shift_v,
                     height=height, width=width or height, max_keyframes=max_keyframes, seed=seed,
                     batch_size=batch_size, show=show if strip else 0)
    if strip and r.frames is not None:
        write_strip(strip, r.frames, f"{task} shift={shift}: success {r.rate:.2f}")
    lo, hi = r.interval
    return {"task": task, "shift": str(shift), "agent": agent, "checkpoint": checkpoint, "step": getattr(ag, "step", None),
            "episodes": int(len(r.successes)), "success": r.rate, "ci_low": lo, "ci_high": hi,
            "mean_keyframes": float(r.steps.mean()), "azimuths": r.azimuths.tolist()}


def _is_number(s) -> bool:
    try:
        float(s)
        return True
    except (TypeError, ValueError):
        return False


def _image_size(checkpoint: str) -> int:
    from gem3d_jax import checkpoint as ckpt_lib

    d = ckpt_lib.read_config_dict(checkpoint) or {}
    return int(d.get("collect", {}).get("height", 64))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="policy run directory")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--agent", default="policy", choices=["policy", "oracle", "random"])
    p.add_argument("--task", required=True)
    p.add_argument("--shift", default="none", choices=["none", "moderate", "large"])
    p.add_argument("--azimuth", type=float, default=None, help="one exact azimuth (degrees) instead of --shift")
    p.add_argument("--sweep", default=None, help="comma list of azimuths: success vs azimuth, plotted")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-keyframes", type=int, default=25)
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--D", type=int, default=32, help="voxel grid of the oracle / random agents")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--strip", default=None)
    args = p.parse_args(argv)
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    kw = dict(episodes=args.episodes, max_keyframes=args.max_keyframes, batch_size=args.batch_size, seed=args.seed,
              step=args.step, agent=args.agent, D=args.D, height=args.height)
    if args.sweep:
        angles = [float(a) for a in args.sweep.split(",")]
        rows = [evaluate_checkpoint(args.checkpoint, args.task, a, **kw) for a in angles]
        for r in rows:
            print(f"azimuth {float(r['shift']):+6.1f}: success {r['success']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]")
        _plot_sweep(rows, (args.out or f"sweep_{args.task}.json").replace(".json", ".png"), args.task)
    else:
        shift = args.azimuth if args.azimuth is not None else args.shift
        rows = [evaluate_checkpoint(args.checkpoint, args.task, shift, strip=args.strip, **kw)]
        r = rows[0]
        print(f"{args.task} shift={shift} agent={args.agent}: success {r['success']:.3f} "
              f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}] (95% Wilson) over {r['episodes']} episodes, "
              f"{r['mean_keyframes']:.1f} keyframes on average")
    if args.out:
        from gem3d_jax.checkpoint import write_json_atomic

        write_json_atomic(args.out, rows)
    return 0


def _plot_sweep(rows, path, task):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = [float(r["shift"]) for r in rows]
    s = [r["success"] for r in rows]
    lo = [r["success"] - r["ci_low"] for r in rows]
    hi = [r["ci_high"] - r["success"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.errorbar(a, s, yerr=[lo, hi], marker="o", capsize=3)
    ax.axvspan(-30, 30, color="g", alpha=0.08, label="moderate")
    ax.axvspan(60, 90, color="r", alpha=0.08, label="large")
    ax.axvspan(-90, -60, color="r", alpha=0.08)
    ax.set_xlabel("camera azimuth about the robot base (deg)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(task)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
