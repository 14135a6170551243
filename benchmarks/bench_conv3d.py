"""The translation head's full-resolution 3D convolutions, fwd+bwd, per implementation, dilation and dtype.

Why: the `default` policy preset's train step took 98 ms at batch 8 on an H100 (2026-12-25), ~5x its flop share of
the earlier token-grid head's. XLA's cost analysis puts 71% of its 2.5 TFLOP in the three dilated (1, 2, 4) k = 3
context convolutions on the D = 48, 64-channel volume (``PolicyConfig.trans_context``; policy/heads.py). This times
one such convolution alone, with its gradients to the input and the kernel, for each ``conv3d_same`` path: 'lax'
(XLA's convolution, cuDNN on a GPU, with the kernel dilated), 's2b' (the same function as an undilated convolution
on the d^3 interleaved sub-grids) and 'shift' (k^3 shifted matmuls), so the step's time can be put on a path.

    python -m benchmarks.bench_conv3d                      # the default head's shape: batch 8, D 48, 64 -> 64
    python -m benchmarks.bench_conv3d --batch 2 --grid 16 --channels 8 --impls lax,s2b,shift   # CPU-sized

Prints a markdown table (ms, TFLOP/s achieved on the conv's 2 k^3 C_in C_out flops per output voxel, x3 for
fwd+bwd) and writes it to --out when given.
"""

from __future__ import annotations

import argparse
import json
import sys

from benchmarks._timing import log, measure


def conv_flops(batch: int, grid: int, cin: int, cout: int, k: int = 3) -> float:
    """Forward flops of one stride-1 'SAME' conv (multiply-adds x 2); its backward (input + kernel) is twice that."""
    return 2.0 * batch * grid ** 3 * k ** 3 * cin * cout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--grid", type=int, default=48, help="voxels per axis (D)")
    ap.add_argument("--channels", type=int, default=64, help="C_in = C_out (the head's voxel_dim)")
    ap.add_argument("--dilations", default="1,2,4")
    ap.add_argument("--impls", default="lax,s2b", help="comma-separated conv3d_same paths: lax, s2b, shift")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--max-s", type=float, default=1.0, help="seconds of timed calls per row at most")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    for name, v in (("batch", a.batch), ("grid", a.grid), ("channels", a.channels)):
        if v < 1:
            ap.error(f"--{name} must be >= 1, got {v}")
    try:
        dils = [int(d) for d in a.dilations.split(",") if d]
    except ValueError:
        ap.error(f"--dilations must be comma-separated ints, got {a.dilations!r}")
    if not dils or min(dils) < 1:
        ap.error(f"--dilations must be ints >= 1, got {a.dilations!r}")
    impls = [i for i in a.impls.split(",") if i]
    bad = [i for i in impls if i not in ("lax", "s2b", "shift")]
    if bad or not impls:
        ap.error(f"--impls: choose from lax, s2b, shift; got {a.impls!r}")
    dtypes = [d for d in a.dtypes.split(",") if d]
    if not dtypes or any(d not in ("float32", "bfloat16") for d in dtypes):
        ap.error(f"--dtypes: float32 and/or bfloat16, got {a.dtypes!r}")

    import jax
    import jax.numpy as jnp

    from gem3d_jax.nn.layers import conv3d_same

    dev = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
    log(f"jax {jax.__version__}, {dev}; batch {a.batch}, D {a.grid}, {a.channels} -> {a.channels} channels")
    x0 = jax.random.normal(jax.random.key(0), (a.batch, a.grid, a.grid, a.grid, a.channels))
    w0 = jax.random.normal(jax.random.key(1), (3, 3, 3, a.channels, a.channels)) * 0.05
    fl = 3 * conv_flops(a.batch, a.grid, a.channels, a.channels)
    rows = []
    for dt in dtypes:
        x, w = x0.astype(dt), w0.astype(dt)
        for d in dils:
            for impl in impls:
                def loss(xx, ww, impl=impl, d=d):
                    return jnp.sum(conv3d_same(xx, ww, impl, d).astype(jnp.float32) ** 2)

                fn = jax.jit(jax.grad(loss, (0, 1)))
                try:
                    jax.block_until_ready(fn(x, w))
                    ms, n = measure(fn, (x, w), reps=50, max_s=a.max_s)
                except Exception as e:  # e.g. out of memory: reported in the table, the others go on
                    log(f"{dt} d={d} {impl}: {type(e).__name__}: {str(e)[:200]}")
                    rows.append(dict(dtype=dt, dilation=d, impl=impl, ms=None, tflops=None, reps=0))
                    continue
                rows.append(dict(dtype=dt, dilation=d, impl=impl, ms=ms, tflops=fl / ms / 1e9, reps=n))
                log(f"{dt} d={d} {impl}: {ms:.3f} ms fwd+bwd ({fl / ms / 1e9:.3g} TFLOP/s, {n} calls)")
    lines = [f"# The head's 3D convolution, fwd+bwd ({dev})", "",
             f"`python -m benchmarks.bench_conv3d {' '.join(argv if argv is not None else sys.argv[1:])}`; batch "
             f"{a.batch}, D = {a.grid}, {a.channels} -> {a.channels} channels, k = 3, gradients to input and kernel; "
             f"median ms; TFLOP/s on {fl / 1e12:.3f} TFLOP (the conv's fwd + bwd multiply-adds x 2).", "",
             "| dtype | dilation | impl | ms | TFLOP/s | x lax |", "|---|---|---|---|---|---|"]
    for r in rows:
        base = next((q for q in rows if q["dtype"] == r["dtype"] and q["dilation"] == r["dilation"]
                     and q["impl"] == "lax"), None)
        ratio = f"{r['ms'] / base['ms']:.2f}" if (base and base["ms"] and r["ms"]) else "-"
        ms = f"{r['ms']:.3f}" if r["ms"] else "failed"
        tf = f"{r['tflops']:.3g}" if r["tflops"] else "-"
        lines.append(f"| {r['dtype']} | {r['dilation']} | {r['impl']} | {ms} | {tf} | {ratio} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
        with open(a.out.rsplit(".", 1)[0] + ".json", "w") as f:
            json.dump(dict(device=dev, rows=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
