"""Weak scaling of the data-parallel train steps over 1, 2 and 4 GPUs of one host.

    python -m benchmarks.bench_scaling --preset paper --devices 1,2,4 --out benchmarks/scaling_paper.md

One command: the launcher runs itself once per device count N in a subprocess that sees only the first N GPUs
(``CUDA_VISIBLE_DEVICES``), so each N gets a fresh process and its own devices. The per-device batch is fixed
(``--per-device-batch``, default 1: the paper's batch of 1), so the global batch is per-device x N and

    throughput(N) = global batch / median step time   (samples/s)
    efficiency(N) = throughput(N) / (N x throughput(1))

(the goal of issue 8: >= 0.9 at 2 GPUs and >= 0.8 at 4 for the paper preset). Timed steps, per N:

    pretrain_geometry  GEM3D pretraining step with rendering off (the paper's first render_delta steps)
    pretrain_render    the same with splatting of the supervision views on (the rest of pretraining)
    policy             the policy step of the preset (multi-step distillation from a randomly initialised teacher)

Models come from ``experiments/configs.py`` (``pretrain_preset(name).model``, ``policy_preset(name).policy``); the
batches are synthetic (random images, points in the workspace box, random actions) at the preset's image size. Each
step is compiled ahead of time (compile time reported separately), run ``--warmup`` times, then timed ``--steps``
times (each to ``block_until_ready``); the median is reported. The table also counts the all-reduce / all-gather
ops of each compiled program: all-reduces are the gradient sums; an all-gather means some work is replicated
rather than split (e.g. a renderer kernel the SPMD partitioner cannot split, see ``parallel.sharded_render``).

Smoke test on CPU (forced host devices, one process per N): ``--cpu-devices 2 --preset tiny --steps 2 --warmup 1``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

BENCHES = ("pretrain_geometry", "pretrain_render", "policy")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------------------- worker


def _jit_init(init):
    """(graphdef, state) of ``init() -> (graphdef, state)`` computed by one compiled program."""
    import jax

    box = {}

    def build():
        box["graphdef"], st = init()
        return st

    state = jax.jit(build)()
    return box["graphdef"], state


def _pretrain_batch(cfg, run, b: int, rng, with_views: bool) -> dict:
    """Synthetic pretraining batch of b scenes at the preset's image size (see pretrain.losses for the keys)."""
    import numpy as np

    from envs import cameras

    h, w = run.collect.height, run.collect.width
    lo, hi = cfg.bounds_array()
    pts = rng.uniform(lo, hi, (b, h, w, 3)).astype(np.float32)
    batch = dict(rgb=rng.uniform(0, 1, (b, h, w, 3)).astype(np.float32), points=pts,
                 valid=rng.uniform(size=(b, h, w)) > 0.2)
    for i, n in enumerate(cfg.stage_sizes):
        batch[f"gt_points_{i}"] = rng.uniform(lo, hi, (b, n, 3)).astype(np.float32)
        batch[f"gt_mask_{i}"] = np.ones((b, n), bool)
    if with_views:
        v = max(1, run.data.num_sup_views)
        rig = cameras.surround_rig(h, w, v)
        batch["sup_rgb"] = rng.uniform(0, 1, (b, v, h, w, 3)).astype(np.float32)
        batch["sup_K"] = np.broadcast_to(np.asarray(rig.K, np.float32), (b, v, 3, 3)).copy()
        batch["sup_cam2world"] = np.broadcast_to(np.asarray(rig.cam2world, np.float32), (b, v, 4, 4)).copy()
        batch["sup_mask"] = np.ones((b, v), bool)
    return batch


def _policy_batch(cfg, run, b: int, rng) -> dict:
    """Synthetic policy batch (train_step.BATCH_KEYS) of b samples at the preset's image size."""
    import numpy as np

    h, w = run.collect.height, run.collect.width
    lo, hi = cfg.bounds_array
    L = cfg.max_lang_len

    def obs():
        rgb = rng.uniform(0, 1, (b, h, w, 3)).astype(np.float32)
        return rgb, rng.uniform(lo, hi, (b, h, w, 3)).astype(np.float32), rng.uniform(size=(b, h, w)) > 0.2

    (rgb, pts, val), (nrgb, npts, nval) = obs(), obs()
    q = rng.normal(size=(b, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return dict(rgb=rgb, points=pts, valid=val, next_rgb=nrgb, next_points=npts, next_valid=nval,
                proprio=rng.uniform(0, 1, (b, cfg.proprio_dim)).astype(np.float32),
                lang_ids=rng.integers(1, cfg.vocab_size, (b, L)).astype(np.int32), lang_mask=np.ones((b, L), bool),
                action_pos=(lo + rng.uniform(0.2, 0.8, (b, 3)) * (hi - lo)).astype(np.float32), action_quat=q,
                action_grip=rng.integers(0, 2, (b,)).astype(np.int32),
                action_coll=rng.integers(0, 2, (b,)).astype(np.int32))


def _time_step(fn, state, batch, key, extra, warmup: int, steps: int) -> tuple[dict, object]:
    import jax

    from gem3d_jax import parallel

    t = time.perf_counter()
    compiled = fn.lower(state, batch, key, *extra).compile()
    compile_s = time.perf_counter() - t
    coll = parallel.collectives(compiled.as_text())
    for _ in range(warmup):
        state, m = compiled(state, batch, key, *extra)
    jax.block_until_ready((state, m) if warmup else state)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = compiled(state, batch, key, *extra)
        jax.block_until_ready((state, m))
        times.append(time.perf_counter() - t)
    loss = float(m["loss"])
    return dict(compile_s=compile_s, step_s=statistics.median(times), step_s_min=min(times),
                all_reduce=coll["all-reduce"], all_gather=coll["all-gather"], loss=loss), state


def worker(args) -> dict:
    import jax
    import numpy as np
    from flax import nnx

    from experiments import configs
    from gem3d_jax import parallel
    from gem3d_jax.pretrain import losses
    from gem3d_jax.pretrain import train as pre_train

    n = jax.device_count()
    if n != args.num_devices:
        raise SystemExit(f"worker for {args.num_devices} device(s) sees {n}: {jax.devices()}")
    mesh = parallel.make_mesh(n)
    B = parallel.global_batch_size(args.per_device_batch, mesh)
    rng = np.random.default_rng(0)
    key = parallel.put_replicated(jax.random.key(0), mesh)
    out = dict(devices=n, device_kind=jax.devices()[0].device_kind, platform=jax.devices()[0].platform,
               global_batch=B, jax=jax.__version__, results={})
    benches = [s for s in args.benches.split(",") if s]
    pre_run = configs.pretrain_preset(args.preset)
    for bench in benches:
        if bench not in BENCHES:
            raise SystemExit(f"unknown bench {bench!r}; choose from {BENCHES}")
        t0 = time.perf_counter()
        if bench.startswith("pretrain"):
            render = bench == "pretrain_render"
            cfg = pre_run.model
            opt = pre_train.make_optimizer(pre_run)
            graphdef, state = _jit_init(lambda: losses.init_train_state(pre_train.build_model(pre_run), opt))
            # each device renders its own scenes (the plain batched renderer would be gathered onto every device)
            render_fn = parallel.sharded_render(pre_train.render_fn_for(pre_run), mesh) if render else None
            raw = losses.make_train_step(graphdef, opt, cfg, render_fn, render, jit=False)
            fn = parallel.shard_step(raw, mesh)
            batch = parallel.put_batch(_pretrain_batch(cfg, pre_run, B, rng, render), mesh)
            extra = ()
        else:
            from gem3d_jax.policy import train_step as ts_lib
            from gem3d_jax.policy.model import PolicyModel
            from gem3d_jax.pretrain.model import Extractor3D

            pol_run = configs.policy_preset(args.preset)
            cfg = pol_run.policy
            teacher = None
            if cfg.uses_teacher:
                ts_lib.check_teacher_config(pre_run.model.extractor, cfg)
                t_gd, t_state = _jit_init(lambda: nnx.split(Extractor3D(pre_run.model.extractor,
                                                                        rngs=nnx.Rngs(1))))
                teacher = (t_gd, t_state)
            graphdef, state = _jit_init(lambda: ts_lib.init_train_state(PolicyModel(cfg, rngs=nnx.Rngs(0)), cfg))
            step = ts_lib.make_train_step(graphdef, cfg, teacher)
            pstep = parallel.shard_policy_step(step, mesh)
            fn = pstep.jitted
            batch = parallel.put_batch(_policy_batch(cfg, pol_run, B, rng), mesh)
            extra = (pstep.teacher_state,)
        state = parallel.put_replicated(state, mesh)
        setup_s = time.perf_counter() - t0
        r, state = _time_step(fn, state, batch, key, extra, args.warmup, args.steps)
        r.update(setup_s=setup_s, throughput=B / r["step_s"])
        out["results"][bench] = r
        print(f"[{n} device(s)] {bench}: {r['step_s'] * 1e3:.1f} ms/step, {r['throughput']:.2f} samples/s "
              f"(compile {r['compile_s']:.0f} s, all-reduce {r['all_reduce']}, all-gather {r['all_gather']})",
              flush=True)
        del state, batch, fn
    return out


# ------------------------------------------------------------------------------------------------- launcher


def _visible_gpus() -> list[str]:
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env:
        return [d for d in env.split(",") if d.strip()]
    try:
        lines = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, check=True).stdout.splitlines()
        return [str(i) for i, line in enumerate(lines) if line.startswith("GPU ")]
    except (OSError, subprocess.CalledProcessError):
        return []


def run_all(args) -> list[dict]:
    counts = [int(x) for x in args.devices.split(",") if x]
    if 1 not in counts:
        counts = [1] + counts  # efficiency needs throughput(1)
    gpus = [] if args.cpu_devices else _visible_gpus()
    if args.cpu_devices:
        counts = [c for c in counts if c <= args.cpu_devices]
    elif max(counts) > len(gpus):
        raise SystemExit(f"--devices {args.devices}: only {len(gpus)} GPU(s) visible ({gpus}); "
                         "use --cpu-devices N to smoke-test on CPU")
    rows = []
    tmp = tempfile.mkdtemp(prefix="bench_scaling_")
    for n in counts:
        env = dict(os.environ)
        env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("NCCL_NVLS_ENABLE", "0")  # never NVLink multicast on shared hosts (device notes)
        if args.cpu_devices:
            flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
            env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])
            env["JAX_PLATFORMS"] = "cpu"
        else:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(gpus[:n])
        path = os.path.join(tmp, f"n{n}.json")
        cmd = [sys.executable, "-m", "benchmarks.bench_scaling", "--worker", "--num-devices", str(n),
               "--preset", args.preset, "--benches", args.benches, "--per-device-batch", str(args.per_device_batch),
               "--steps", str(args.steps), "--warmup", str(args.warmup), "--json", path]
        print(f"== {n} device(s): {' '.join(cmd[2:])}", flush=True)
        rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        if rc != 0:
            raise SystemExit(f"worker for {n} device(s) failed with exit code {rc}")
        with open(path) as f:
            rows.append(json.load(f))
    return rows


def to_markdown(rows: list[dict], args, command: str) -> str:
    base = {b: x for r in rows if r["devices"] == 1 for b, x in r["results"].items()}
    kind = rows[0]["device_kind"]
    lines = [
        f"### Data-parallel weak scaling, preset `{args.preset}` ({kind}, jax {rows[0]['jax']})",
        "",
        f"`{command}`",
        "",
        f"Per-device batch {args.per_device_batch} (the paper's batch of 1 per device), so the global batch is "
        f"{args.per_device_batch} x N; synthetic batches; median of {args.steps} timed steps after {args.warmup} "
        "warm-up steps. Throughput = global batch / step time; efficiency = throughput(N) / (N x throughput(1)).",
        "",
        "| step | devices | global batch | ms / step | samples / s | efficiency | compile s | all-reduce | "
        "all-gather | loss |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    benches = [b for b in BENCHES if any(b in r["results"] for r in rows)]
    for b in benches:
        for r in rows:
            if b not in r["results"]:
                continue
            x, n = r["results"][b], r["devices"]
            eff = x["throughput"] / (n * base[b]["throughput"]) if b in base else float("nan")
            lines.append(f"| {b} | {n} | {r['global_batch']} | {x['step_s'] * 1e3:.1f} | {x['throughput']:.2f} | "
                         f"{eff:.2f} | {x['compile_s']:.0f} | {x['all_reduce']} | {x['all_gather']} | "
                         f"{x['loss']:.4g} |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper", help="tiny | default | paper (experiments/configs.py)")
    p.add_argument("--devices", default="1,2,4", help="device counts to run (1 is always added)")
    p.add_argument("--benches", default=",".join(BENCHES), help=f"comma list of {BENCHES}")
    p.add_argument("--per-device-batch", type=int, default=1, help="rows per device (paper: 1)")
    p.add_argument("--steps", type=int, default=10, help="timed steps (median reported)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps after compiling")
    p.add_argument("--cpu-devices", type=int, default=0,
                   help="smoke test on CPU: force this many host devices at most (one process per count)")
    p.add_argument("--out", default=None, help="write the markdown table here (appended if the file exists)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--num-devices", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        res = worker(args)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
        return
    command = "python -m benchmarks.bench_scaling " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = run_all(args)
    md = to_markdown(rows, args, command)
    print(md)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "a") as f:
            f.write(md + "\n")


if __name__ == "__main__":
    main()
