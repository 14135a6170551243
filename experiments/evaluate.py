"""Closed-loop view-shift evaluation of a trained policy (or the oracle / random agents).

    python -m experiments.evaluate --checkpoint runs/policy_tiny_meat_on_grill_multi_step --task meat_on_grill --shift moderate
    python -m experiments.evaluate --checkpoint DIR --task turn_tap --azimuth 45        # one exact angle
    python -m experiments.evaluate --checkpoint DIR --task turn_tap --elevation 20 --distance 0.2   # higher, farther
    python -m experiments.evaluate --checkpoint DIR --task turn_tap --sweep -90,-60,-30,0,30,60,90   # success vs azimuth plot
    python -m experiments.evaluate --checkpoint GEM3D_DIR,PERACT_DIR --labels gem3d,peract --task turn_tap \\
        --sweep -90,-60,-30,0,30,60,90 --sweep-elevation -30,-15,0,15,30 --episodes 20   # azimuth x elevation heat-map
    python -m experiments.evaluate --agent oracle --task close_jar --D 32 --episodes 20

Camera shifts (envs/viewshift.py): the azimuth rotates the front camera about the vertical axis through the robot
base (the paper's shift; --shift samples it per episode: moderate |a| <= 30, large 60 <= |a| <= 90); the elevation
moves it along its vertical great circle about the look-at point (+ = higher, distance kept; the front camera is at
40 deg); the distance moves it along its viewing ray (+ = farther; it is 1 m away). Every cell of a sweep uses the
same episodes (env seed --seed), so cells differ only by the camera.

Prints the success rate with a 95% Wilson interval; --out writes JSON (a sweep also writes its plot beside it, .png);
--strip writes a frame strip PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from gem3d_jax.errors import ConfigError, UnknownNameError, cli

_ENVS: dict = {}  # task -> env, so repeated evaluations in one process share its compiled functions
_AGENTS: dict = {}  # (checkpoint, step) -> Agent, the most recent few (each holds a compiled act function)
_MAX_AGENTS = 2


def load_env(task: str):
    """The task's env, built once per process (``envs.rollout.compiled`` caches per env object)."""
    import envs

    if task not in _ENVS:
        _ENVS[task] = envs.load(task)
    return _ENVS[task]


def _preset_D() -> int:
    """The oracle / random agents' voxel grid when none is given: the tiny preset's (a policy reads its own)."""
    from experiments.configs import policy_preset

    return policy_preset("tiny").policy.D


def make_agent(kind: str, checkpoint: str | None, env, D: int | None = None, step: int | None = None,
               oracle_parts: tuple = ()):
    """The agent of ``--agent``; with ``oracle_parts`` (policy only) a MixedAgent whose named action parts are the
    oracle's."""
    from envs import workspace
    from gem3d_jax.policy.agent import Agent, MixedAgent, OracleAgent, RandomAgent

    if kind == "policy":
        if not checkpoint:
            raise ConfigError("--checkpoint", checkpoint, "is required for --agent policy (a policy run directory)")
        k = (os.path.abspath(checkpoint), step)
        if k not in _AGENTS:
            while len(_AGENTS) >= _MAX_AGENTS:
                _AGENTS.pop(next(iter(_AGENTS)))
            _AGENTS[k] = Agent.load(checkpoint, step)
        if oracle_parts:
            pol = _AGENTS[k]
            return MixedAgent(pol, OracleAgent(env, pol.cfg.bounds_array, pol.cfg.D), oracle_parts)
        return _AGENTS[k]
    if kind == "oracle":
        return OracleAgent(env, workspace.bounds_array(), D or _preset_D())
    if kind == "random":
        return RandomAgent(workspace.bounds_array(), D or _preset_D())
    raise UnknownNameError("--agent", kind, "must be one of 'policy', 'oracle', 'random'")


def evaluate_checkpoint(checkpoint, task, shift="none", *, episodes=10, max_keyframes=25, batch_size=16, seed=1000,
                        step=None, agent="policy", D=None, height=None, width=None, strip=None, show=4,
                        elevation=0.0, distance=0.0, oracle_parts=()) -> dict:
    """One evaluation: ``episodes`` episodes of ``task`` (env seed ``seed``) under one camera shift.

    ``shift``: 'none' | 'moderate' | 'large' (azimuths sampled per episode) or an azimuth in degrees (number or
    numeric string); ``elevation`` (deg) and ``distance`` (m) add the same elevation / distance shift to every
    episode (envs/viewshift.py). ``oracle_parts`` (a subset of trans, rot, grip, coll; policy only): those parts of
    each action are the oracle's (gem3d_jax.policy.agent.MixedAgent), to tell which head fails. Returns a JSON-able
    dict: success, 95% Wilson ci_low / ci_high, per-episode ``successes`` (0/1), azimuths, wall_s and the settings."""
    from gem3d_jax.evaluation import run_episodes, write_strip

    t0 = time.perf_counter()
    env = load_env(task)
    ag = make_agent(agent, checkpoint, env, D, step, tuple(oracle_parts))
    if height is None:
        height = width = _image_size(checkpoint) if agent == "policy" else 64
    shift_v = float(shift) if _is_number(shift) else shift
    r = run_episodes(env, ag, task=task, instruction_of=env.instruction, num_episodes=episodes, shift=shift_v,
                     height=height, width=width or height, max_keyframes=max_keyframes, seed=seed,
                     batch_size=batch_size, show=show if strip else 0, elevation_deg=float(elevation),
                     distance_m=float(distance))
    if strip and r.frames is not None:
        write_strip(strip, r.frames, f"{task} shift={shift}: success {r.rate:.2f}")
    lo, hi = r.interval
    return {"task": task, "shift": str(shift), "elevation": float(elevation), "distance": float(distance),
            "agent": agent, "oracle_parts": list(oracle_parts), "checkpoint": checkpoint,
            "step": getattr(ag, "step", None),
            "episodes": int(len(r.successes)), "success": r.rate, "ci_low": lo, "ci_high": hi,
            "successes": [int(x) for x in r.successes], "seed": int(seed), "max_keyframes": int(max_keyframes),
            "mean_keyframes": float(r.steps.mean()), "azimuths": r.azimuths.tolist(),
            "diverged": int(sum(r.diverged)) if r.diverged is not None else 0, "wall_s": round(time.perf_counter() - t0, 2)}


def _oracle_parts(args) -> tuple:
    """--oracle-parts as a tuple of names ('' = none)."""
    return tuple(x.strip() for x in args.oracle_parts.split(",") if x.strip())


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


def _floats(s: str, flag: str) -> list[float]:
    try:
        return [float(a) for a in s.split(",") if a.strip()]
    except ValueError:
        raise ConfigError(flag, s, "must be a comma list of numbers") from None


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--checkpoint", default=None, help="policy run directory; a comma list with --sweep (one panel each)")
    a("--labels", default=None, help="comma list of names for the checkpoints' panels (default: folder names)")
    a("--step", type=int, default=None, help="checkpoint step (default: latest)")
    a("--agent", default="policy", choices=["policy", "oracle", "random"], help="default: %(default)s")
    a("--oracle-parts", default="",
      help="comma list of action parts the oracle gives instead of the policy (trans, rot, grip, coll): which "
           "head's errors fail the episodes (default: none)")
    a("--task", required=True)
    a("--shift", default="none", choices=["none", "moderate", "large"],
      help="azimuth level, sampled per episode (default: %(default)s)")
    a("--azimuth", type=float, default=None, help="one exact azimuth (degrees) instead of --shift")
    a("--elevation", type=float, default=0.0,
      help="elevation shift (degrees, + = higher) about the look-at point, distance kept (default: %(default)s)")
    a("--distance", type=float, default=0.0,
      help="distance shift (metres, + = farther) along the viewing ray (default: %(default)s)")
    a("--sweep", default=None, help="comma list of azimuths: success vs azimuth, plotted")
    a("--sweep-elevation", default=None,
      help="comma list of elevation shifts: with --sweep, the azimuth x elevation grid, drawn as a heat-map")
    a("--episodes", type=int, default=20, help="episodes per evaluation (per sweep cell) (default: %(default)s)")
    a("--max-keyframes", type=int, default=25, help="default: %(default)s")
    a("--batch-size", type=int, default=20, help="default: %(default)s")
    a("--seed", type=int, default=1000, help="env seed of the episodes (default: %(default)s)")
    a("--D", type=int, default=None, help="voxel grid of the oracle / random agents (default: the tiny preset's D, "
                                          "the resolution at which the oracle keeps the experts' success)")
    a("--height", type=int, default=None, help="image size (default: the checkpoint's)")
    a("--out", default=None, help="JSON of the results (default for a sweep: sweep_<task>.json)")
    a("--strip", default=None, help="frame strip PNG of a few episodes")
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, tok in enumerate(argv[:-1]):  # "--sweep -90,0,90": a list that starts with a minus sign is a value
        if tok in ("--sweep", "--sweep-elevation", "--azimuth", "--elevation", "--distance") and \
                argv[i + 1][:1] == "-" and _is_number(argv[i + 1].split(",")[0]):
            argv[i], argv[i + 1] = f"{tok}={argv[i + 1]}", ""
    args = p.parse_args([a for a in argv if a != ""])
    if args.sweep_elevation and not args.sweep:
        p.error("--sweep-elevation needs --sweep (the azimuths of the grid; use --sweep 0 for elevation alone)")
    return args


def check_args(args, ckpts) -> None:
    """The door: every argument and every --checkpoint folder is checked before an env, agent or program is built
    (ConfigError / DataError naming the flag or the folder)."""
    from envs.tasks import task_class
    from gem3d_jax import config as config_lib
    from gem3d_jax import rundir
    from gem3d_jax.evaluation import check_arguments

    task_class(args.task)  # UnknownNameError listing the tasks
    from gem3d_jax.policy.agent import MIXABLE_PARTS

    parts = _oracle_parts(args)
    bad = [x for x in parts if x not in MIXABLE_PARTS]
    if bad:
        raise ConfigError("--oracle-parts", args.oracle_parts, f"must be a comma list of {sorted(MIXABLE_PARTS)}")
    if parts and args.agent != "policy":
        raise ConfigError("--oracle-parts", args.oracle_parts, "applies to --agent policy only")
    if args.agent == "policy":
        for ck in ckpts:
            if not ck:
                raise ConfigError("--checkpoint", ck, "is required for --agent policy (a policy run directory)")
            rundir.read_run(ck, "policy")  # a pretraining directory says so
    if args.D is not None and config_lib.count(4, 160).check(args.D):
        raise ConfigError("--D", args.D, config_lib.count(4, 160).check(args.D))
    if args.step is not None and config_lib.count(0).check(args.step):
        raise ConfigError("--step", args.step, "must be an int >= 0 (a saved checkpoint step)")
    size = args.height or 64
    azimuths = _floats(args.sweep, "--sweep") if args.sweep else [args.azimuth if args.azimuth is not None else 0.0]
    elevations = _floats(args.sweep_elevation, "--sweep-elevation") if args.sweep_elevation else [args.elevation]
    flags = {"num_episodes": "--episodes", "max_keyframes": "--max-keyframes", "batch_size": "--batch-size",
             "seed": "--seed", "height": "--height", "width": "--height", "shift": "--azimuth" if not args.sweep
             else "--sweep", "elevation_deg": "--elevation" if not args.sweep_elevation else "--sweep-elevation",
             "distance_m": "--distance"}
    try:
        for a in azimuths:
            for el in elevations:
                check_arguments(num_episodes=args.episodes, height=size, width=size, max_keyframes=args.max_keyframes,
                                batch_size=args.batch_size, seed=args.seed, shift=a, elevation_deg=el,
                                distance_m=args.distance)
    except ConfigError as e:
        raise ConfigError(flags.get(e.field, e.field), e.value, e.allowed) from None


@cli
def main(argv=None) -> int:
    args = parse(argv)
    ckpts = [c for c in (args.checkpoint or "").split(",") if c] or [None]
    check_args(args, ckpts)
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    kw = dict(episodes=args.episodes, max_keyframes=args.max_keyframes, batch_size=args.batch_size, seed=args.seed,
              step=args.step, agent=args.agent, D=args.D, height=args.height,
              oracle_parts=_oracle_parts(args))
    labels = [s for s in (args.labels or "").split(",") if s] or [os.path.basename(os.path.normpath(c or args.agent))
                                                                  for c in ckpts]
    if len(labels) != len(ckpts):
        raise ConfigError("--labels", args.labels, f"must name {len(ckpts)} panel(s), one per --checkpoint")
    if args.sweep:
        out = args.out or f"sweep_{args.task}.json"
        azs = _floats(args.sweep, "--sweep")
        els = _floats(args.sweep_elevation, "--sweep-elevation") if args.sweep_elevation else [args.elevation]
        rows = []
        for ck, lab in zip(ckpts, labels):
            for el in els:
                for a in azs:
                    r = evaluate_checkpoint(ck, args.task, a, elevation=el, distance=args.distance, **kw)
                    r["label"] = lab
                    rows.append(r)
                    print(f"{lab}: azimuth {a:+6.1f} elevation {el:+5.1f}: success {r['success']:.2f} "
                          f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] ({r['episodes']} episodes)", flush=True)
        png = os.path.splitext(out)[0] + ".png"
        if args.sweep_elevation:
            plot_heatmap(rows, png, args.task)
        else:
            _plot_sweep(rows, png, args.task)
        args.out = out
    else:
        if len(ckpts) > 1:
            raise ConfigError("--checkpoint", args.checkpoint, "may name several folders only with --sweep")
        shift = args.azimuth if args.azimuth is not None else args.shift
        rows = [evaluate_checkpoint(ckpts[0], args.task, shift, strip=args.strip, elevation=args.elevation,
                                    distance=args.distance, **kw)]
        r = rows[0]
        extra = (f" elevation {args.elevation:+g} deg" if args.elevation else "") + \
                (f" distance {args.distance:+g} m" if args.distance else "")
        print(f"{args.task} shift={shift}{extra} agent={args.agent}: success {r['success']:.3f} "
              f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}] (95% Wilson) over {r['episodes']} episodes, "
              f"{r['mean_keyframes']:.1f} keyframes on average")
    if args.out:
        from gem3d_jax.checkpoint import write_json_atomic

        write_json_atomic(args.out, rows)
        print(f"wrote {args.out}")
    return 0


def _plot_sweep(rows, path, task):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    for lab in dict.fromkeys(r.get("label", "") for r in rows):
        rs = [r for r in rows if r.get("label", "") == lab]
        a = [float(r["shift"]) for r in rs]
        s = [r["success"] for r in rs]
        lo = [r["success"] - r["ci_low"] for r in rs]
        hi = [r["ci_high"] - r["success"] for r in rs]
        ax.errorbar(a, s, yerr=[lo, hi], marker="o", capsize=3, label=lab or None)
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


def heatmap_grid(rows, label=None):
    """(azimuths (A,), elevations (E,), success (E, A) with NaN where a cell is missing) of one panel's rows."""
    import numpy as np

    rs = [r for r in rows if label is None or r.get("label") == label]
    azs = sorted({float(r["shift"]) for r in rs})
    els = sorted({float(r["elevation"]) for r in rs})
    grid = np.full((len(els), len(azs)), np.nan)
    for r in rs:
        grid[els.index(float(r["elevation"])), azs.index(float(r["shift"]))] = r["success"]
    return azs, els, grid


def plot_heatmap(rows, path, task):
    """One heat-map panel per checkpoint: success (%) over azimuth (x) and elevation shift (y), cells annotated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs.viewshift import front_spherical

    el0 = front_spherical()[1]
    labels = list(dict.fromkeys(r.get("label", "") for r in rows))
    fig, axes = plt.subplots(1, len(labels), figsize=(4.2 * len(labels) + 1.2, 3.6), squeeze=False,
                             layout="constrained")
    im = None
    for i_ax, (ax, lab) in enumerate(zip(axes[0], labels)):
        azs, els, g = heatmap_grid(rows, lab)
        im = ax.imshow(100 * g, origin="lower", cmap="viridis", vmin=0, vmax=100, aspect="auto")
        ax.set_xticks(range(len(azs)), [f"{a:g}" for a in azs])
        ax.set_yticks(range(len(els)), [f"{e:+g} ({el0 + e:g})" for e in els])
        for i in range(len(els)):
            for j in range(len(azs)):
                if g[i, j] == g[i, j]:
                    ax.text(j, i, f"{100 * g[i, j]:.0f}", ha="center", va="center", fontsize=7,
                            color="w" if g[i, j] < 0.6 else "k")
        n = {r["episodes"] for r in rows if r.get("label", "") == lab}
        ax.set_title(f"{lab} ({'/'.join(map(str, sorted(n)))} episodes a cell)", fontsize=8)
        ax.set_xlabel("azimuth about the robot base (deg)")
        if i_ax == 0:
            ax.set_ylabel("elevation shift (deg) (elevation)")
    fig.colorbar(im, ax=axes[0].tolist(), label="success (%)")
    fig.suptitle(f"{task}: success under azimuth x elevation shifts", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
