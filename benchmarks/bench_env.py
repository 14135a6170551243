"""Physics throughput of the batched MJX world: physics steps/s at several batch sizes.

    python -m benchmarks.bench_env --tasks pick_block,close_jar --scenes 1,64,1024 --frames 20 --out benchmarks/env.md

For each task and batch size: compile time (AOT, separate) and the median over ``--repeats`` runs of a
``--frames``-frame execute-like rollout (each frame = ``substeps`` physics steps with a moving mocap target),
reported as physics scene-steps/s (scenes x substeps x frames / s) and control frames/s.
Also ``--expert``: full expert episodes/s per task at one batch size (collection speed, images excluded).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def bench_physics(env, scenes: int, frames: int, repeats: int):
    from envs.world import ControlAction

    def rollout(state):
        p0 = state.data.mocap_pos[0]
        q0 = state.data.mocap_quat[0]

        def body(s, t):
            off = 0.05 * jnp.sin(0.3 * t.astype(jnp.float32))
            a = ControlAction(pos=p0 + jnp.array([off, -off, 0.0]), quat=q0, finger=jnp.float32(1.0))
            return env.step(s, a), None

        s, _ = jax.lax.scan(body, state, jnp.arange(frames))
        return s

    keys = jax.random.split(jax.random.key(0), scenes)
    var = jnp.zeros((scenes,), jnp.int32)
    state = jax.jit(jax.vmap(env.reset))(keys, var)
    fn = jax.jit(jax.vmap(rollout))
    t = time.perf_counter()
    exe = fn.lower(state).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(exe(state))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(exe(state))
        times.append(time.perf_counter() - t)
    dt = statistics.median(times)
    steps = scenes * frames * env.config.substeps
    return dict(compile_s=compile_s, run_s=dt, steps_per_s=steps / dt, frames_per_s=scenes * frames / dt)


def bench_expert(env, scenes: int):
    from envs import rollout

    keys = jax.random.split(jax.random.key(1), scenes)
    var = jnp.asarray(np.arange(scenes) % env.num_variations, jnp.int32)
    runner = rollout.compiled(env, "expert")
    compile_s = runner.warmup(keys, var)
    t = time.perf_counter()
    s0, s1, dense, kfs = runner(keys, var)
    succ = np.asarray(rollout.compiled(env, "success")(s1))
    jax.block_until_ready(dense)
    dt = time.perf_counter() - t
    return dict(compile_s=compile_s, run_s=dt, episodes_per_s=scenes / dt, success=float(succ.mean()))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="pick_block")
    p.add_argument("--scenes", default="1,64,1024")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--expert", type=int, default=0, help="also time expert episodes at this batch size")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    import envs

    rows = [f"device: {_device()}, jax {jax.__version__}", "",
            "| task | scenes | compile s | physics scene-steps/s | control frames/s |", "|---|---|---|---|---|"]
    for task in args.tasks.split(","):
        env = envs.load(task)
        for n in [int(x) for x in args.scenes.split(",")]:
            r = bench_physics(env, n, args.frames, args.repeats)
            rows.append(f"| {task} | {n} | {r['compile_s']:.1f} | {r['steps_per_s']:,.0f} | {r['frames_per_s']:,.0f} |")
            print(rows[-1], flush=True)
    if args.expert:
        rows += ["", "| task | scenes | compile s | run s | expert episodes/s | expert success |", "|---|---|---|---|---|---|"]
        for task in args.tasks.split(","):
            env = envs.load(task)
            r = bench_expert(env, args.expert)
            rows.append(
                f"| {task} | {args.expert} | {r['compile_s']:.1f} | {r['run_s']:.2f} | {r['episodes_per_s']:,.1f} | {r['success']:.3f} |"
            )
            print(rows[-1], flush=True)
    text = "\n".join(rows)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
