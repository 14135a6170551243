"""Expert success of the paper's twelve tasks over seeded episodes spread over all variations.

    python -m experiments.expert_success                         # 100 episodes per task, all twelve tasks
    python -m experiments.expert_success --tasks turn_tap --episodes 20 --out /tmp/es
    python -m experiments.expert_success --tasks open_drawer --episodes 32 --oracle-d 32   # + the oracle agent

Episode i of a task has variation i % num_variations and env key fold_in(fold_in(key(seed), task index), i).
Physics is compiled once per *scene* (both tasks of a scene run the same ``execute`` program: their MJCF is
identical) and once for the baseline scene ``pick_block``; keyframes run one macro step at a time for a batch of
``--batch`` scenes. Writes ``<out>.md`` (table, command, date, device), ``<out>.csv`` and ``<out>.png`` (bar plot).
Timing: compile time of ``execute`` per scene, and scene-steps/s (physics steps of all scenes per second of
run time, compile excluded) per scene at the batch size, next to pick_block's measured in the same run.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import os
import platform
import sys
import time

from experiments._cli import HelpFormatter
from gem3d_jax.errors import ConfigError, cli

RANDOM_KEYFRAMES = 5  # keyframes of a random episode (the negative baseline)


def _device_line() -> str:
    import jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform} ({kind}), {os.cpu_count()} CPU cores, jax {jax.__version__}, {platform.node()}"


def episode_keys(env, seed: int, ids):
    """Env keys (B,) and variations (B,) int32 of episodes ``ids`` (B,) of ``env``'s task: episode i has variation
    i % num_variations and key fold_in(fold_in(key(seed), task index), i) (the module docstring)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs import tasks

    ti = tasks.ALL_TASKS.index(env.name) if env.name in tasks.ALL_TASKS else 99
    base = jax.random.fold_in(jax.random.key(seed), ti)
    ids = np.asarray(ids)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(ids))
    return keys, jnp.asarray(ids % env.num_variations, jnp.int32)


def run_scene(names, episodes: int, batch: int, seed: int, random_episodes: int = 0, log=print,
              oracle_d: int = 0) -> list[dict]:
    """Run the experts of the tasks ``names`` (one scene) and return one result row per task; with
    ``random_episodes`` > 0 also that many episodes of RANDOM_KEYFRAMES random keyframes per task; with
    ``oracle_d`` > 0 also the oracle agent on the same episodes: the expert's keyframes quantised into the policy's
    action labels at D = ``oracle_d`` (voxel centres, 5-degree bins; ``gem3d_jax.policy.agent.OracleAgent``) and
    executed by the same controller (it acts from the state, so nothing is rendered)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs import rollout, tasks
    from envs.tasks.expert import random_keyframes

    envs_ = [tasks.load(n) for n in names]
    jit_ex = rollout.compiled(envs_[0], "execute")
    ex = None
    steps_per_kf = envs_[0].config.frames_per_keyframe * envs_[0].config.substeps
    rows = []
    compile_s = None
    for env in envs_:
        ti = tasks.ALL_TASKS.index(env.name) if env.name in tasks.ALL_TASKS else 99
        base = jax.random.fold_in(jax.random.key(seed), ti)
        reset = rollout.compiled(env, "reset")
        succ_fn = rollout.compiled(env, "success")
        kf_fn = jax.jit(jax.vmap(env.expert_keyframes))
        V = env.num_variations
        n_batches = -(-episodes // batch)
        succ = np.zeros(n_batches * batch, bool)
        orc = np.zeros(n_batches * batch, bool)
        if oracle_d > 0:
            from envs import workspace
            from gem3d_jax.policy.agent import OracleAgent

            quantise = OracleAgent(env, workspace.bounds_array(), oracle_d)._quantise
        var_all = np.arange(n_batches * batch) % V
        run_s = 0.0
        steps = 0
        for bi in range(n_batches):
            ids = np.arange(bi * batch, (bi + 1) * batch)
            keys, var = episode_keys(env, seed, ids)
            s = reset(keys, var)
            kfs = kf_fn(s)
            s_reset = s
            K = kfs.pos.shape[1]
            for k in range(K):
                a = jax.tree.map(lambda x: x[:, k], kfs)
                if ex is None:  # compile the scene's execute once (ahead of time, timed alone)
                    t0 = time.perf_counter()
                    ex = jit_ex.lower(s, a).compile()
                    compile_s = time.perf_counter() - t0
                t0 = time.perf_counter()
                s, _ = ex(s, a)
                jax.block_until_ready(s.data.qpos)
                run_s += time.perf_counter() - t0
                steps += batch * steps_per_kf
            succ[ids] = np.asarray(succ_fn(s))
            if oracle_d > 0:
                q, so = quantise(kfs), s_reset
                for k in range(K):
                    so, _ = ex(so, jax.tree.map(lambda x: x[:, k], q))
                orc[ids] = np.asarray(succ_fn(so))
        succ, var_all, orc = succ[:episodes], var_all[:episodes], orc[:episodes]
        rnd_ok = rnd_n = 0
        if random_episodes > 0:
            rkey = jax.random.fold_in(base, 10**6)
            for bi in range(-(-random_episodes // batch)):
                ids = np.arange(bi * batch, (bi + 1) * batch)
                keys = jax.vmap(lambda i: jax.random.fold_in(rkey, i))(jnp.asarray(ids))
                s = reset(keys, jnp.asarray(ids % V, jnp.int32))
                kfs = jax.vmap(lambda k: random_keyframes(jax.random.fold_in(k, 1), RANDOM_KEYFRAMES))(keys)
                for k in range(RANDOM_KEYFRAMES):
                    s, _ = ex(s, jax.tree.map(lambda x: x[:, k], kfs))
                ok = np.asarray(succ_fn(s))[: max(0, min(batch, random_episodes - bi * batch))]
                rnd_ok += int(ok.sum())
                rnd_n += len(ok)
        per_var = [float(succ[var_all == v].mean()) if np.any(var_all == v) else float("nan") for v in range(V)]
        row = dict(
            task=env.name,
            scene=env.scene_name or env.name,
            episodes=episodes,
            successes=int(succ.sum()),
            rate=float(succ.mean()),
            worst_variation=float(np.nanmin(per_var)),
            per_variation=";".join(f"{p:.2f}" for p in per_var),
            keyframes=int(env.num_expert_keyframes),
            compile_s=round(float(compile_s), 1),
            scene_steps_per_s=round(steps / run_s, 1) if run_s > 0 else float("nan"),
            batch=batch,
            random_episodes=rnd_n,
            random_successes=rnd_ok,
            oracle_d=int(oracle_d),
            oracle_successes=int(orc.sum()) if oracle_d > 0 else -1,
        )
        log(f"{env.name}: {row['successes']}/{episodes} ({100 * row['rate']:.1f}%), worst variation "
            f"{100 * row['worst_variation']:.0f}%, execute compile {row['compile_s']} s, "
            f"{row['scene_steps_per_s']:.0f} scene-steps/s at batch {batch}"
            + (f"; random keyframes {rnd_ok}/{rnd_n}" if rnd_n else "")
            + (f"; oracle (D = {oracle_d}) {int(orc.sum())}/{episodes}" if oracle_d > 0 else ""))
        rows.append(row)
    return rows


def baseline(batch: int, log=print) -> dict:
    """Compile time and scene-steps/s of ``execute`` in the world's pick_block scene at ``batch`` scenes."""
    import jax
    import jax.numpy as jnp

    from envs import rollout, tasks

    env = tasks.load("pick_block")
    keys = jax.random.split(jax.random.key(0), batch)
    s = rollout.compiled(env, "reset")(keys, jnp.zeros(batch, jnp.int32))
    kfs = jax.jit(jax.vmap(env.expert_keyframes))(s)
    t0 = time.perf_counter()
    ex = rollout.compiled(env, "execute").lower(s, jax.tree.map(lambda x: x[:, 0], kfs)).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(3):
        s, _ = ex(s, jax.tree.map(lambda x: x[:, k], kfs))
    jax.block_until_ready(s.data.qpos)
    run_s = time.perf_counter() - t0
    sps = 3 * batch * env.config.frames_per_keyframe * env.config.substeps / run_s
    log(f"pick_block (baseline): execute compile {compile_s:.1f} s, {sps:.0f} scene-steps/s at batch {batch}")
    return dict(compile_s=round(compile_s, 1), scene_steps_per_s=round(sps, 1))


def write_outputs(out: str, rows: list[dict], base: dict | None, command: str, device: str, wall_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fields = list(rows[0].keys())
    tmp = out + ".csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out + ".csv")

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    names = [r["task"] for r in rows]
    vals = [100 * r["rate"] for r in rows]
    bars = ax.bar(names, vals, color=["#4C72B0" if v >= 95 else "#C44E52" for v in vals])
    ax.axhline(95, color="gray", ls="--", lw=1, label="95 % target")
    for b_, v in zip(bars, vals):
        ax.text(b_.get_x() + b_.get_width() / 2, v + 1, f"{v:.0f}", ha="center", fontsize=8)
    ax.set_ylim(0, 108)
    ax.set_ylabel("expert success (%)")
    ax.set_title(f"Scripted experts, {rows[0]['episodes']} seeded episodes per task")
    ax.tick_params(axis="x", labelsize=8, rotation=15)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out + ".png.tmp.png")
    plt.close(fig)
    os.replace(out + ".png.tmp.png", out + ".png")

    oracle = any(r.get("oracle_d", 0) > 0 for r in rows)
    lines = [
        "# Expert success",
        "",
        f"- command: `{command}`",
        f"- date: {datetime.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
        f"- device: {device}",
        f"- wall time: {wall_s:.0f} s (compile included)",
        "- episode i of a task: variation i % num_variations, key fold_in(fold_in(key(seed), task index), i)",
        f"- random keyframes: episodes of {RANDOM_KEYFRAMES} random keyframes (envs.tasks.expert.random_keyframes), "
        "the negative baseline",
    ] + ([
        "- oracle agent: the same episodes with the expert's keyframes quantised into the policy's action labels "
        "(voxel centres at D, 5-degree bins) and executed by the same controller",
    ] if oracle else []) + [
        "",
        "| task | scene | success | rate | worst variation | per variation | keyframes | execute compile (s) "
        "| scene-steps/s | random keyframes |" + (" oracle agent |" if oracle else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if oracle else ""),
    ]
    for r in rows:
        pv = r["per_variation"]
        pv = pv if len(pv) <= 40 else pv[:37] + "..."
        lines.append(
            f"| {r['task']} | {r['scene']} | {r['successes']}/{r['episodes']} | {100 * r['rate']:.1f} % | "
            f"{100 * r['worst_variation']:.0f} % | {pv} | {r['keyframes']} | {r['compile_s']} | "
            f"{r['scene_steps_per_s']:.0f} | "
            + (f"{r['random_successes']}/{r['random_episodes']} |" if r["random_episodes"] else "- |")
            + (f" {r['oracle_successes']}/{r['episodes']} (D = {r['oracle_d']}) |" if oracle else "")
        )
    if base is not None:
        lines += [
            "",
            f"Baseline (same run, batch {rows[0]['batch']}): pick_block `execute` compiles in {base['compile_s']} s "
            f"and runs {base['scene_steps_per_s']:.0f} scene-steps/s. Compile time: `execute` compiled ahead of time "
            "once per scene (the second task of a scene reuses it). Ratios to pick_block:",
            "",
        ]
        seen = set()
        for r in rows:
            if r["scene"] in seen:
                continue
            seen.add(r["scene"])
            lines.append(
                f"- {r['scene']}: {r['scene_steps_per_s'] / base['scene_steps_per_s']:.2f}x pick_block's steps/s, "
                f"compile {r['compile_s'] / base['compile_s']:.2f}x"
            )
    lines += ["", f"![expert success]({os.path.basename(out)}.png)", ""]
    tmp = out + ".md.tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(lines))
    os.replace(tmp, out + ".md")


@cli
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--tasks", default="all", help="comma list of task names, or 'all' (the twelve paper tasks)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per task")
    p.add_argument("--batch", type=int, default=16, help="scenes per batched call")
    p.add_argument("--seed", type=int, default=0, help="collection seed")
    p.add_argument("--out", default="results/expert_success", help="output path without extension")
    p.add_argument("--random", type=int, default=0, help="also run this many random-keyframe episodes per task")
    p.add_argument("--oracle-d", type=int, default=0,
                   help="also run the oracle agent (expert keyframes through the policy's labels) at this D; 0: off")
    p.add_argument("--no-baseline", action="store_true", help="skip the pick_block timing baseline")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    args = p.parse_args(argv)
    for flag, v, lo in (("--episodes", args.episodes, 1), ("--batch", args.batch, 1), ("--random", args.random, 0),
                        ("--seed", args.seed, 0), ("--oracle-d", args.oracle_d, 0)):
        if v < lo:
            raise ConfigError(flag, v, f"must be an int >= {lo}")

    from envs import rollout, tasks

    names = list(tasks.ALL_TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    for n in names:
        tasks.task_class(n)  # unknown names fail here, before anything is compiled
    if not args.no_cache:
        rollout.enable_compilation_cache()
    t_start = time.perf_counter()
    base = None if args.no_baseline else baseline(args.batch)
    rows = []
    for scene, scene_tasks in tasks.TASK_SCENES.items():
        sel = [n for n in scene_tasks if n in names]
        if sel:
            rows += run_scene(sel, args.episodes, args.batch, args.seed, args.random, oracle_d=args.oracle_d)
    for n in names:
        if n not in tasks.ALL_TASKS:
            rows += run_scene([n], args.episodes, args.batch, args.seed, args.random, oracle_d=args.oracle_d)
    command = "python -m experiments.expert_success " + " ".join(argv if argv is not None else sys.argv[1:])
    write_outputs(args.out, rows, base, command.strip(), _device_line(), time.perf_counter() - t_start)
    print(f"wrote {args.out}.md, .csv, .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
