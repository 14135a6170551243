"""Reproduce a results table: GEM3D against its baselines under camera shifts, in one command.

    python -m experiments.table --preset default --name ablation3 \\
        --tasks phone_on_base,meat_on_grill,turn_tap --methods gem3d,peract --seeds 0
    python -m experiments.table --preset tiny --name smoke --tasks meat_on_grill --methods gem3d,peract --episodes 4

Trains whatever is missing (pretraining data and teacher, demonstrations, one multi-task policy per method and
seed), evaluates the checkpoints at 80% and at the end on the train view and keeps the better (paper protocol),
evaluates that one under moderate and large shifts, and appends rows to ``results/<name>.csv`` and rewrites
``results/<name>.md`` and ``results/<name>.png`` (success vs shift level per method). Every row records the
command, commit, device and wall time. Rows accumulate across runs (a later run adds seeds or methods).

Methods: gem3d (multi-step distillation), single_step, pretrain_finetune, peract (no pretraining, no
distillation), manigaussian_distill (our distillation with the ManiGaussian-style reconstruction model as teacher).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import os
import subprocess
import sys
import time

METHODS = {
    "gem3d": ("multi_step", "gem3d"),
    "single_step": ("single_step", "gem3d"),
    "pretrain_finetune": ("pretrain_finetune", "gem3d"),
    "peract": ("none", None),
    "manigaussian_distill": ("multi_step", "manigaussian"),
}
FIELDS = ["name", "method", "seed", "task", "shift", "success", "ci_low", "ci_high", "episodes", "checkpoint_step",
          "train_view_success_80", "train_view_success_100", "train_steps", "train_wall_s", "eval_wall_s",
          "device", "commit", "command", "date"]
PAPER = {  # paper Table 2 (six view-shift tasks, averages): success % train / moderate / large
    "gem3d": {"none": None, "moderate": 40.7, "large": 36.1},
    "manigaussian": {"none": None, "moderate": 23.0, "large": 19.1},
}


def commit() -> str:
    try:
        c = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True).stdout.strip()
        return c + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


def device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}".strip(":")


def teacher_dir(preset: str, kind: str, tasks_override=None) -> str:
    """Train (if missing) and return the pretraining run for a teacher kind ('gem3d' | 'manigaussian')."""
    from experiments import configs
    from gem3d_jax.pretrain import train as pre_train

    run = configs.pretrain_preset(preset)
    if kind == "manigaussian":
        run = dataclasses.replace(run, method="manigaussian", workdir=run.workdir + "_manigaussian")
    if not os.path.exists(os.path.join(run.workdir, "export", "params.npz")):
        t = time.perf_counter()
        s = pre_train.train(run)
        print(f"pretrained {kind} teacher in {time.perf_counter() - t:.0f} s ({run.workdir})", flush=True)
    return run.workdir


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="default", choices=["tiny", "default", "paper"])
    p.add_argument("--name", default="viewshift")
    p.add_argument("--tasks", default="phone_on_base,meat_on_grill,turn_tap")
    p.add_argument("--methods", default="gem3d,peract")
    p.add_argument("--seeds", default="0")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per task per shift")
    p.add_argument("--steps", type=int, default=None, help="policy train steps (default: the preset's)")
    p.add_argument("--shifts", default="none,moderate,large")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    import envs
    from experiments import configs
    from experiments.evaluate import evaluate_checkpoint
    from gem3d_jax.policy import train as pol_train

    tasks = tuple(t for t in args.tasks.split(",") if t)
    for t in tasks:
        envs.load(t)
    methods = [m for m in args.methods.split(",") if m]
    for m in methods:
        if m not in METHODS:
            raise SystemExit(f"unknown method {m!r}; choose from {sorted(METHODS)}")
    shifts = [s for s in args.shifts.split(",") if s]
    command = "python -m experiments.table " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = []
    os.makedirs(args.out, exist_ok=True)
    csv_path = os.path.join(args.out, f"{args.name}.csv")
    for seed in [int(s) for s in args.seeds.split(",")]:
        for m in methods:
            distill, tkind = METHODS[m]
            run = configs.policy_preset(args.preset)
            tag = "-".join(tasks)
            run = dataclasses.replace(
                run, workdir=f"{run.workdir}_{args.name}_{m}_s{seed}",
                policy=run.policy.replace(distill=distill, **({"total_steps": args.steps} if args.steps else {})),
                data=dataclasses.replace(run.data, tasks=tasks),
                train=dataclasses.replace(run.train, seed=seed, **({"steps": args.steps} if args.steps else {})),
            )
            if tkind is not None:
                run = dataclasses.replace(run, teacher=teacher_dir(args.preset, tkind))
            t0 = time.perf_counter()
            summ = pol_train.train(run)
            train_wall = time.perf_counter() - t0
            n_eval = args.episodes or run.eval.episodes
            kw = dict(episodes=n_eval, max_keyframes=run.eval.max_keyframes, batch_size=min(run.eval.batch_size, n_eval),
                      seed=run.eval.seed + 10_000 * seed)
            steps = pol_train.save_fraction_steps(run)
            # paper protocol: the 80% and final checkpoints on the train view, keep the better
            t1 = time.perf_counter()
            train_view = {}
            for st in steps:
                rs = [evaluate_checkpoint(run.workdir, t, "none", step=st, **kw) for t in tasks]
                train_view[st] = (sum(r["success"] for r in rs) / len(rs), rs)
            best = max(steps, key=lambda s: (train_view[s][0], s))
            for shift in shifts:
                per_task = train_view[best][1] if shift == "none" else [
                    evaluate_checkpoint(run.workdir, t, shift, step=best, **kw) for t in tasks]
                for r in per_task:
                    rows.append({
                        "name": args.name, "method": m, "seed": seed, "task": r["task"], "shift": shift,
                        "success": r["success"], "ci_low": r["ci_low"], "ci_high": r["ci_high"],
                        "episodes": r["episodes"], "checkpoint_step": best,
                        "train_view_success_80": train_view[steps[0]][0], "train_view_success_100": train_view[steps[-1]][0],
                        "train_steps": summ["steps"], "train_wall_s": round(train_wall, 1),
                        "eval_wall_s": round(time.perf_counter() - t1, 1), "device": device(), "commit": commit(),
                        "command": command, "date": datetime.datetime.now().isoformat(timespec="seconds"),
                    })
                    print(f"{m} seed {seed} {r['task']} {shift}: {r['success']:.2f}", flush=True)
            _append_csv(csv_path, rows[-len(tasks) * len(shifts):])
    all_rows = _read_csv(csv_path)
    write_markdown(os.path.join(args.out, f"{args.name}.md"), all_rows, args.name)
    plot(os.path.join(args.out, f"{args.name}.png"), all_rows, args.name)
    print(f"wrote {csv_path}, {args.name}.md, {args.name}.png")
    return 0


def _append_csv(path, rows):
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        if new:
            w.writeheader()
        w.writerows(rows)


def _read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def summarise(rows):
    """{method: {shift: (mean over seeds of the task-mean success, std over seeds, n_seeds)}}."""
    import numpy as np

    out = {}
    for m in sorted({r["method"] for r in rows}):
        out[m] = {}
        for sh in ("none", "moderate", "large"):
            per_seed = {}
            for r in rows:
                if r["method"] == m and r["shift"] == sh:
                    per_seed.setdefault(r["seed"], []).append(float(r["success"]))
            if per_seed:
                v = np.array([np.mean(x) for x in per_seed.values()])
                out[m][sh] = (float(v.mean()), float(v.std()), len(v))
    return out


def write_markdown(path, rows, name):
    s = summarise(rows)
    lines = [f"# {name}: success rate (%) under camera shifts", "",
             "Mean over tasks, then mean +- std over training seeds; relative drop = (train - shifted) / train.", "",
             "| method | train view | moderate (+-30 deg) | large (60-90 deg) | drop moderate | drop large | seeds |",
             "|---|---|---|---|---|---|---|"]
    for m, d in s.items():
        def f(sh):
            return f"{100 * d[sh][0]:.1f} +- {100 * d[sh][1]:.1f}" if sh in d else "-"

        def drop(sh):
            if sh in d and "none" in d and d["none"][0] > 0:
                return f"{100 * (d['none'][0] - d[sh][0]) / d['none'][0]:.1f}%"
            return "-"

        n = max(v[2] for v in d.values())
        lines.append(f"| {m} | {f('none')} | {f('moderate')} | {f('large')} | {drop('moderate')} | {drop('large')} | {n} |")
    lines += ["", "Paper (Table 2, six tasks, RLBench): GEM3D 40.7 / 36.1 (moderate / large), drops 22.0% / 29.7%; "
              "ManiGaussian 23.0 / 19.1, drops 41.6% / 51.5%.", "", "## Per task", "",
              "| method | seed | task | shift | success | 95% CI | episodes | ckpt step | device | commit | train s | eval s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['seed']} | {r['task']} | {r['shift']} | {100 * float(r['success']):.0f} | "
                     f"[{100 * float(r['ci_low']):.0f}, {100 * float(r['ci_high']):.0f}] | {r['episodes']} | "
                     f"{r['checkpoint_step']} | {r['device']} | {r['commit']} | {r['train_wall_s']} | {r['eval_wall_s']} |")
    cmds = sorted({r["command"] for r in rows})
    lines += ["", "Commands:", ""] + [f"    {c}" for c in cmds]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def plot(path, rows, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = summarise(rows)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    levels = ["none", "moderate", "large"]
    for m, d in s.items():
        xs = [i for i, l in enumerate(levels) if l in d]
        ax.errorbar(xs, [100 * d[levels[i]][0] for i in xs], yerr=[100 * d[levels[i]][1] for i in xs], marker="o",
                    capsize=3, label=m)
    ax.set_xticks(range(3), ["train view", "moderate", "large"])
    ax.set_ylabel("success rate (%)")
    ax.set_title(name)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
