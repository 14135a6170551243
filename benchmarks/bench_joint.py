"""Throughput of the joint 3D baselines' train step (issue 18) against PerAct's, measured in one process.

The two joint baselines are PerAct's policy plus an auxiliary branch that renders the decoder volume d0 against the
demonstration's surround views: GNFactor's NeRF (volume quadrature along ``nerf_rays`` rays,
gem3d_jax/policy/aux_gnfactor.py) and ManiGaussian's Gaussians (regressed from d0, splatted, plus the dynamics
branch on o_{t+1}'s views; gem3d_jax/policy/aux_manigaussian.py). The branch is their whole extra cost, so the
figure to report is each one's step time as a multiple of PerAct's at the same preset, batch and device.

Per method: the preset's policy run (``experiments.configs.policy_preset``, as a joint baseline through
``policy_aux``), a randomly initialised model (weights do not change the cost), the whole jitted train step
(``gem3d_jax.policy.train_step.make_train_step``: augmentation, forward, backward, AdamW) on a synthetic batch at the
preset's image size and batch size (``bench_scaling._policy_batch`` plus 8 surround views of the same size, their
cameras the surround8 rig). All methods are compiled first; then ``--steps`` rounds each time one step of every
method in turn (after ``--warmup`` untimed steps), and each method's median is reported.

    python -m benchmarks.bench_joint --preset tiny --steps 5          # CPU, ~1 min (the smoke test)
    GEM3D_COMMIT=<hash> python -m benchmarks.bench_joint --preset default --out $OUT/bench_joint_default.md   # GPU
    python -m benchmarks.bench_joint --preset default --methods peract --set policy.conv_impl=lax   # one option's cost
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

METHODS = {"peract": "none", "manigaussian_joint": "manigaussian", "gnfactor": "gnfactor"}


def sup_views(run, b: int, rng) -> dict:
    """The auxiliary branches' supervision for a batch of b: 8 surround views of o_t (and o_{t+1}) at the preset's
    image size, with the surround8 rig's intrinsics and poses."""
    import numpy as np

    from envs import cameras

    h, w = run.collect.height, run.collect.width
    ring = cameras.named_rig("surround8", h, w)
    V = int(np.asarray(ring.K).shape[0])
    return dict(sup_rgb=rng.uniform(0, 1, (b, V, h, w, 3)).astype(np.float32),
                next_sup_rgb=rng.uniform(0, 1, (b, V, h, w, 3)).astype(np.float32),
                sup_K=np.broadcast_to(np.asarray(ring.K, np.float32), (b, V, 3, 3)).copy(),
                sup_cam2world=np.broadcast_to(np.asarray(ring.cam2world, np.float32), (b, V, 4, 4)).copy())


def build_method(preset: str, method: str, batch_size: int | None, seed: int = 0, sets: tuple = ()) -> dict:
    """One method's compiled train step with its state and batch: {method, aux, batch, compile_s, fn, args}.
    sets: ``FIELD=VALUE`` overrides of the preset's run (``policy.conv_impl=s2b``), as the CLIs' ``--FIELD VALUE``."""
    import jax
    import numpy as np
    from flax import nnx

    from benchmarks.bench_scaling import _policy_batch
    from experiments import configs
    from gem3d_jax.policy import train_step as ts_lib
    from gem3d_jax.policy.model import PolicyModel

    if method not in METHODS:
        raise SystemExit(f"unknown method {method!r}; choose from {sorted(METHODS)}")
    run = configs.policy_preset(preset)
    if sets:
        from gem3d_jax import config as config_lib

        run = config_lib.apply_overrides(run, ["--" + kv for kv in sets])
    # PerAct is the policy without distillation: the joint baselines are PerAct plus their branch
    run = configs.policy_aux(run, METHODS[method]) if METHODS[method] != "none" else run
    cfg = run.policy.replace(distill="none")
    B = batch_size or run.train.batch_size
    rng = np.random.default_rng(seed)
    batch = _policy_batch(cfg, run, B, rng)
    if cfg.aux != "none":
        batch.update(sup_views(run, B, rng))
    batch = {k: jax.numpy.asarray(v) for k, v in batch.items()}
    graphdef, state = ts_lib.init_train_state(PolicyModel(cfg, rngs=nnx.Rngs(seed)), cfg)
    step = ts_lib.make_train_step(graphdef, cfg, None)
    key = jax.random.key(seed)
    t = time.perf_counter()
    compiled = step.jitted.lower(state, batch, key, None).compile()
    return dict(method=method, aux=cfg.aux, batch=B, compile_s=time.perf_counter() - t, fn=compiled,
                state=state, args=(batch, key, None))


def time_methods(built: list[dict], warmup: int, steps: int) -> list[dict]:
    """Median step time of each built method. The methods' steps alternate (one step of each per round), so a
    machine whose speed drifts during the run (a shared CPU) slows them alike and their ratio holds."""
    import jax

    for b in built:
        for _ in range(warmup):
            b["state"], _ = b["fn"](b["state"], *b["args"])
        jax.block_until_ready(b["state"])
    times = {b["method"]: [] for b in built}
    loss = {}
    for _ in range(steps):
        for b in built:
            t = time.perf_counter()
            b["state"], m = b["fn"](b["state"], *b["args"])
            jax.block_until_ready((b["state"], m))
            times[b["method"]].append(time.perf_counter() - t)
            loss[b["method"]] = m["loss"]
    rows = []
    for b in built:
        ts = times[b["method"]]
        med = statistics.median(ts)
        rows.append(dict(method=b["method"], aux=b["aux"], batch=b["batch"], compile_s=b["compile_s"],
                         step_ms=1e3 * med, step_ms_min=1e3 * min(ts), steps_per_s=1.0 / med,
                         loss=float(loss[b["method"]])))
    return rows


def markdown(rows: list[dict], preset: str, device: str, commit: str, sets=()) -> str:
    base = next((r for r in rows if r["method"] == "peract"), None)
    extra = "".join(f" --set {kv}" for kv in sets)
    lines = [f"# Joint baselines' train step, preset {preset}", "",
             f"Device {device}; commit {commit}; `python -m benchmarks.bench_joint --preset {preset}{extra}`. Whole jitted "
             "train step (augmentation, forward, backward, AdamW), synthetic batch; median over the timed steps.", "",
             "| method | branch | batch | compile (s) | step (ms) | steps/s | x PerAct's step |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['step_ms'] / base['step_ms']:.2f}" if base else "-"
        lines.append(f"| {r['method']} | {r['aux']} | {r['batch']} | {r['compile_s']:.1f} | {r['step_ms']:.1f} | "
                     f"{r['steps_per_s']:.2f} | {ratio} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--preset", default="tiny", help="experiments/configs.py preset (tiny, tiny20, small, default, "
                                                     "paper)")
    ap.add_argument("--methods", default="peract,manigaussian_joint,gnfactor", help="comma-separated, of "
                                                                                   f"{', '.join(METHODS)}")
    ap.add_argument("--batch", type=int, default=None, help="batch size (default: the preset's)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps after the compile")
    ap.add_argument("--steps", type=int, default=10, help="timed steps (the median is reported)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of the preset's run for every method (repeatable): policy.conv_impl=s2b")
    ap.add_argument("--out", default=None, help="write the table (markdown) here and the rows beside it as .json")
    args = ap.parse_args(argv)
    bad = [kv for kv in args.set if "=" not in kv]
    if bad:
        raise SystemExit(f"--set {bad[0]!r}: expected FIELD=VALUE (e.g. policy.conv_impl=s2b)")
    from experiments.configs import PRESETS

    if args.preset not in PRESETS:
        raise SystemExit(f"--preset {args.preset!r}: choose from {', '.join(PRESETS)}")
    if args.steps < 1:
        raise SystemExit(f"--steps {args.steps}: must be >= 1")
    from experiments.table import commit as run_commit, device as run_device

    device = run_device()
    methods = list(dict.fromkeys(s for s in args.methods.split(",") if s))
    built = []
    for m in methods:
        built.append(build_method(args.preset, m, args.batch, sets=tuple(args.set)))
        print(f"{m}: compiled in {built[-1]['compile_s']:.0f} s", flush=True)
    rows = time_methods(built, args.warmup, args.steps)
    for r in rows:
        print(f"{r['method']}: {r['step_ms']:.1f} ms/step ({r['steps_per_s']:.2f} steps/s, batch {r['batch']})",
              flush=True)
    commit = run_commit()  # $GEM3D_COMMIT where the tree is no git checkout (the GPU machine); "+dirty" if edited
    table = markdown(rows, args.preset, device, commit, args.set)
    print(table)
    if args.out:
        from gem3d_jax.checkpoint import write_json_atomic, write_text_atomic

        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        write_text_atomic(args.out, table)
        write_json_atomic(os.path.splitext(args.out)[0] + ".json", dict(preset=args.preset, device=device,
                                                                        commit=commit, sets=args.set, rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
