"""Gaussian-splatting renderer benchmark: gem3d_jax.splat.render against gsplat 1.5.3 (``rasterization``).

Scene: N random Gaussians in a 0.8 m cube around the workspace centre, seen by 8 cameras on a ring
(``envs.cameras.ring_rig``), 128x128, 1 or 8 scenes. First checks that both renderers give the same images on
these scenes (coverage >= 50 %; max |diff| and PSNR between them), then times forward and forward+backward
(gradient of the summed image w.r.t. every Gaussian parameter), median of many runs with device sync, for each
of our backends (the tiled XLA path and the Pallas GPU kernel; the backend that actually ran is printed) and for
gsplat when torch + gsplat are importable with CUDA. Prints a table with the ratios and the floor (FLOPs and
bytes of the work, docs/ARCHITECTURE.md §5.1) and writes it as markdown to ``--out``.

GPU machine (H100; whole run < 6 min including compiles and gsplat's ~70 s CUDA build):
    python -m benchmarks.bench_splat --out benchmarks/splat_h100.md
CPU smoke test of the script itself:
    python -m benchmarks.bench_splat --quick --out /tmp/splat_quick.md
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import traceback

import numpy as np

REFERENCE_GSPLAT_MS = {  # fwd+bwd, one H100 (issue #4): (N, scenes) -> ms
    (16384, 1): 1.43, (16384, 8): 3.05, (65536, 1): 2.28, (65536, 8): 6.66,
}
H100_FP32_FLOPS = 60e12  # sustained non-tensor-core FP32 (docs/ARCHITECTURE.md §5.1)
H100_BYTES_PER_S = 3.0e12  # device-to-device copy bandwidth measured on the GPU machine
BACKGROUND = (0.1, 0.2, 0.3)
T0 = time.perf_counter()


def log(*a):
    print(f"[{time.perf_counter() - T0:7.1f}s]", *a, flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="markdown file for the results table")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CPU check of the script)")
    p.add_argument("--sizes", default="16384,65536", help="Gaussians per scene, comma separated")
    p.add_argument("--scenes", default="1,8", help="scenes per batch, comma separated")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--res", type=int, default=128, help="image height = width")
    p.add_argument("--reps", type=int, default=30, help="timed runs per measurement (median reported)")
    p.add_argument("--backends", default="tiled,pallas", help="ours: tiled (XLA) and/or pallas (GPU kernel)")
    p.add_argument("--chunk-pallas", type=int, default=4)
    p.add_argument("--chunk-tiled", type=int, default=64)
    p.add_argument("--num-warps", type=int, default=8)
    p.add_argument("--bwd-groups", type=int, default=1,
                   help="the Pallas backward's per-warp partial sums (RasterConfig.bwd_groups: 1 or 8)")
    p.add_argument("--no-gsplat", action="store_true", help="skip gsplat even if importable")
    p.add_argument("--budget-s", type=float, default=330.0, help="skip remaining measurements past this time")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.scenes, a.views, a.res, a.reps = "512", "1,2", 2, 32, 3
        a.chunk_tiled = 32
    a.sizes = [int(x) for x in a.sizes.split(",")]
    a.scenes = [int(x) for x in a.scenes.split(",")]
    a.backends = [x.strip() for x in a.backends.split(",") if x.strip()]
    return a


# ------------------------------------------------------------------------------------------------ scenes


def make_scenes(seed: int, num_scenes: int, n: int):
    """numpy arrays (S, N, ...): means in a 0.8 m cube around the workspace centre, random unit quats, scales
    log-uniform in [4, 12] mm, opacities in [0.1, 0.9] (below both renderers' alpha clamp, which differs:
    0.99 here, 0.999 in some gsplat releases), RGB in [0, 1]."""
    from envs.workspace import WORKSPACE_CENTRE

    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.4, 0.4, (num_scenes, n, 3)) + np.asarray(WORKSPACE_CENTRE)
    q = rng.normal(size=(num_scenes, n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    scales = np.exp(rng.uniform(np.log(0.004), np.log(0.012), (num_scenes, n, 3)))
    opac = rng.uniform(0.1, 0.9, (num_scenes, n))
    colors = rng.uniform(0.0, 1.0, (num_scenes, n, 3))
    f32 = lambda x: x.astype(np.float32)  # noqa: E731
    return dict(means=f32(means), quats=f32(q), scales=f32(scales), opacities=f32(opac), colors=f32(colors))


def time_calls(fn, sync, reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        sync(fn())
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        sync(fn())
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def psnr(a, b) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


# ------------------------------------------------------------------------------------------------- ours


class Ours:
    def __init__(self, args, rig):
        import jax

        from gem3d_jax import splat

        self.jax, self.splat, self.args, self.rig = jax, splat, args, rig
        self.resolved = {}
        for b in args.backends:
            chunk = args.chunk_pallas if b == "pallas" else args.chunk_tiled
            self.resolved[b] = splat.resolve_backend(b, chunk=chunk, num_warps=args.num_warps)
        self.probe_error = None
        if "pallas" in args.backends and self.resolved["pallas"] != "pallas":
            from gem3d_jax.splat import api

            if jax.default_backend() != "gpu":
                self.probe_error = f"not a GPU (platform {jax.default_backend()!r})"
            else:
                self.probe_error = api.probe_pallas(chunk=args.chunk_pallas, num_warps=args.num_warps)

    def gaussians(self, sc):
        import jax.numpy as jnp

        return self.splat.Gaussians(**{k: jnp.asarray(v) for k, v in sc.items()})

    def sizes(self, g):
        """(max_intersections per scene, tile_capacity) covering every scene of the batch with 5 % slack."""
        jax = self.jax
        count = jax.jit(jax.vmap(lambda x: self.splat.count_intersections(x, self.rig, self.args.res,
                                                                          self.args.res)))
        ni, mt = count(g)
        per_scene = int(np.max(np.sum(np.asarray(ni), axis=1)))
        cap = int(np.max(np.asarray(mt)))
        return per_scene, max(256, -(-int(per_scene * 1.05) // 4096) * 4096), max(256, -(-int(cap * 1.05) // 256) * 256)

    def fns(self, backend, max_int, cap):
        jax, splat, a = self.jax, self.splat, self.args
        import jax.numpy as jnp

        chunk = a.chunk_pallas if backend == "pallas" else a.chunk_tiled
        kw = dict(backend=backend, tile_capacity=cap, max_intersections=max_int, chunk=chunk, num_warps=a.num_warps,
                  **({"bwd_groups": a.bwd_groups} if backend == "pallas" else {}))

        def fwd(g):
            o = splat.render(g, self.rig, a.res, a.res, BACKGROUND, **kw)
            return o.rgb, o.alpha, o.depth, o.overflow

        def loss(g):
            return jnp.sum(splat.render(g, self.rig, a.res, a.res, BACKGROUND, **kw).rgb)

        return jax.jit(fwd), jax.jit(jax.grad(loss))


# ----------------------------------------------------------------------------------------------- gsplat


class GSplat:
    def __init__(self, rig, res):
        import gsplat
        import torch

        if not torch.cuda.is_available():
            raise RuntimeError("torch has no CUDA device")
        self.torch, self.gsplat, self.res = torch, gsplat, res
        self.version = getattr(gsplat, "__version__", "?")
        c2w = np.asarray(rig.cam2world, np.float64)
        self.viewmats = torch.tensor(np.linalg.inv(c2w), dtype=torch.float32, device="cuda")  # world -> camera
        self.Ks = torch.tensor(np.asarray(rig.K), dtype=torch.float32, device="cuda")
        self.batched = None  # whether this gsplat accepts a leading scene axis (1.5+); found on first use

    def tensors(self, sc, grad=False):
        t = {k: self.torch.tensor(v, device="cuda") for k, v in sc.items()}
        if grad:
            for v in t.values():
                v.requires_grad_(True)
        return t

    def _call(self, t, s, render_mode, bg):
        torch, V = self.torch, self.viewmats.shape[0]
        kw = dict(near_plane=0.01, far_plane=1e10, radius_clip=0.0, eps2d=0.3, packed=False, tile_size=16,
                  rasterize_mode="classic", render_mode=render_mode)
        if s == 1 or self.batched is False:
            outs = []
            for i in range(s):
                b = None if bg is None else torch.tensor(bg, device="cuda").expand(V, 3).contiguous()
                col, alpha, _ = self.gsplat.rasterization(
                    t["means"][i], t["quats"][i], t["scales"][i], t["opacities"][i], t["colors"][i],
                    self.viewmats, self.Ks, self.res, self.res, backgrounds=b, **kw)
                outs.append((col, alpha))
            return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])
        b = None if bg is None else torch.tensor(bg, device="cuda").expand(s, V, 3).contiguous()
        vm = self.viewmats.expand(s, V, 4, 4).contiguous()
        Ks = self.Ks.expand(s, V, 3, 3).contiguous()
        col, alpha, _ = self.gsplat.rasterization(t["means"], t["quats"], t["scales"], t["opacities"], t["colors"],
                                                  vm, Ks, self.res, self.res, backgrounds=b, **kw)
        return col, alpha

    def render(self, t, s, render_mode="RGB", bg=BACKGROUND):
        if s > 1 and self.batched is None:
            try:
                out = self._call(t, s, render_mode, bg)
                self.batched = True
                return out
            except Exception as e:  # older gsplat: no scene axis
                log(f"gsplat batched call failed ({type(e).__name__}: {str(e)[:120]}); looping over scenes")
                self.batched = False
        return self._call(t, s, render_mode, bg)

    def sync(self, _):
        self.torch.cuda.synchronize()

    def fwd_bwd(self, t, s):
        for v in t.values():
            v.grad = None
        col, _ = self.render(t, s)
        col.sum().backward()
        return None


# ------------------------------------------------------------------------------------------------- floor


def floor_estimate(num_isects: int, scenes: int, views: int, n: int, res: int) -> dict:
    """docs/ARCHITECTURE.md §5.1: ~85 FLOP per (pixel, intersection) pair fwd+bwd without early stop; bytes: projection
    150 B per Gaussian-view, key build + sort 80 B, raster fwd 40 B and bwd (per-intersection rows) 110 B per
    intersection, 20 B per pixel."""
    pairs = 256 * num_isects
    flop = 85.0 * pairs
    byts = 150.0 * scenes * views * n + 230.0 * num_isects + 20.0 * scenes * views * res * res
    return dict(isects=num_isects, pairs=pairs, gflop=flop / 1e9, gbytes=byts / 1e9,
                t_flop_ms=flop / H100_FP32_FLOPS * 1e3, t_mem_ms=byts / H100_BYTES_PER_S * 1e3)


# -------------------------------------------------------------------------------------------------- main


def main(argv=None) -> int:
    args = parse_args(argv)
    import os

    # JAX and torch share the GPU: keep JAX from preallocating 75 % of its memory.
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.45")
    import jax

    from envs.cameras import ring_rig

    log(f"jax {jax.__version__}, devices {jax.devices()}")
    rig = ring_rig(args.views, args.res, args.res)
    ours = Ours(args, rig)
    for b, r in ours.resolved.items():
        why = f" ({ours.probe_error})" if b != r and ours.probe_error else ""
        log(f"backend requested {b!r} -> runs {r!r}{why}")

    gs = None
    gs_note = "not run (--no-gsplat)" if args.no_gsplat else ""
    if not args.no_gsplat:
        try:
            gs = GSplat(rig, args.res)
            gs_note = f"gsplat {gs.version}"
        except Exception as e:
            gs_note = f"absent ({type(e).__name__}: {str(e)[:100]})"
    log(f"peer: {gs_note}")

    rows, checks, notes = [], [], []
    device = str(jax.devices()[0].device_kind) if jax.devices() else "?"
    for n in args.sizes:
        for s in args.scenes:
            if time.perf_counter() - T0 > args.budget_s:
                notes.append(f"N={n}, scenes={s}: skipped (time budget {args.budget_s:.0f} s)")
                continue
            sc = make_scenes(args.seed, s, n)
            g = ours.gaussians(sc)
            wanted, max_int, cap = ours.sizes(g)
            fl = floor_estimate(wanted * s, s, args.views, n, args.res)
            row = dict(n=n, s=s, isects=wanted * s, cap=cap, floor=fl, ours={}, gs=None)
            ref_img, grads = None, {}
            for b in args.backends:
                ran = ours.resolved[b]
                label = b if ran == b else f"{b}->{ran}"
                if label in row["ours"] or (ran != b and ran in args.backends):
                    continue  # the fallback equals a backend measured anyway
                try:
                    fwd, fb = ours.fns(ran, max_int, cap)
                    t = time.perf_counter()
                    rgb, alpha, depth, overflow = jax.block_until_ready(fwd(g))
                    c_fwd = time.perf_counter() - t
                    t = time.perf_counter()
                    grads[ran] = jax.block_until_ready(fb(g))
                    c_fb = time.perf_counter() - t
                    cover = float(np.mean(np.asarray(alpha) > 0.5))
                    row["cover"] = cover
                    row["overflow"] = int(np.sum(np.asarray(overflow)))
                    t_f = time_calls(lambda: fwd(g), jax.block_until_ready, args.reps)
                    t_fb = time_calls(lambda: fb(g), jax.block_until_ready, args.reps)
                    row["ours"][label] = dict(fwd=t_f, fb=t_fb, compile=c_fwd + c_fb)
                    log(f"N={n} S={s} ours[{label}]: fwd {t_f:.3f} ms, fwd+bwd {t_fb:.3f} ms "
                        f"(compile {c_fwd + c_fb:.1f} s), coverage {cover:.2f}, overflow {row['overflow']}, "
                        f"isects/scene {wanted}, cap {cap}")
                    if ref_img is None:
                        ref_img = (np.asarray(rgb), np.asarray(depth))
                    else:
                        d = float(np.max(np.abs(np.asarray(rgb) - ref_img[0])))
                        checks.append(f"N={n} S={s}: {label} vs {list(row['ours'])[0]} max |rgb diff| {d:.2e}")
                except Exception as e:
                    notes.append(f"N={n} S={s} ours[{label}] failed: {type(e).__name__}: {str(e)[:200]}")
                    log(notes[-1])
                    traceback.print_exc()
            if len(grads) == 2:
                a, b_ = grads.values()
                rel = max(float(np.linalg.norm(np.asarray(x) - np.asarray(y)) / (np.linalg.norm(np.asarray(y)) + 1e-30))
                          for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b_)))
                checks.append(f"N={n} S={s}: kernel vs tiled gradient, max relative error over fields {rel:.2e}")
            if gs is not None and time.perf_counter() - T0 < args.budget_s:
                try:
                    tg = gs.tensors(sc)
                    t = time.perf_counter()
                    col, _ = gs.render(tg, s)
                    gs.sync(None)
                    c_gs = time.perf_counter() - t
                    gimg = col.detach().cpu().numpy().reshape(ref_img[0].shape)
                    mx = float(np.max(np.abs(gimg - ref_img[0])))
                    cov = row.get("cover", float("nan"))
                    checks.append(f"N={n} S={s}: ours vs {gs_note} rgb max |diff| {mx:.2e}, "
                                  f"PSNR {psnr(gimg, ref_img[0]):.1f} dB (coverage {cov:.2f})")
                    try:
                        cd, _ = gs.render(tg, s, render_mode="RGB+D", bg=None)
                        gd = cd[..., 3].detach().cpu().numpy().reshape(ref_img[1].shape)
                        dd = float(np.max(np.abs(gd - ref_img[1])))
                        checks.append(f"N={n} S={s}: depth (sum w z) max |diff| {dd:.2e} m")
                    except Exception as e:
                        checks.append(f"N={n} S={s}: gsplat RGB+D failed: {type(e).__name__}: {str(e)[:100]}")
                    import torch

                    with torch.no_grad():
                        t_f = time_calls(lambda: gs.render(tg, s), gs.sync, args.reps)
                    tgg = gs.tensors(sc, grad=True)
                    t_fb = time_calls(lambda: gs.fwd_bwd(tgg, s), gs.sync, args.reps)
                    row["gs"] = dict(fwd=t_f, fb=t_fb, first=c_gs, batched=gs.batched)
                    log(f"N={n} S={s} gsplat: fwd {t_f:.3f} ms, fwd+bwd {t_fb:.3f} ms (first call {c_gs:.1f} s)")
                    log(checks[-2] if "depth" in checks[-1] or "RGB+D" in checks[-1] else checks[-1])
                except Exception as e:
                    notes.append(f"N={n} S={s} gsplat failed: {type(e).__name__}: {str(e)[:200]}")
                    log(notes[-1])
                    traceback.print_exc()
            rows.append(row)

    md = report(args, rows, checks, notes, device, gs_note, ours)
    print(md)
    if args.out:
        with open(args.out, "w") as f:
            f.write(md)
        log(f"wrote {args.out}")
    log("done")
    return 0


def report(args, rows, checks, notes, device, gs_note, ours) -> str:
    import jax

    lines = [
        f"## gem3d_jax.splat vs gsplat ({device}, jax {jax.__version__})",
        "",
        f"Command: `python -m benchmarks.bench_splat {' '.join(sys.argv[1:])}`. Scenes: random Gaussians in a "
        f"0.8 m cube, {args.views} ring cameras, {args.res}x{args.res}, background {BACKGROUND}. Peer: {gs_note}. "
        f"Times: median of {args.reps} runs with device sync; fwd+bwd = gradient of the summed image w.r.t. all "
        f"Gaussian parameters.",
        "",
        "Backends: " + ", ".join(f"{b} -> ran {r}" for b, r in ours.resolved.items())
        + (f" (kernel unavailable: {ours.probe_error})" if ours.probe_error else ""),
        "",
        "| N | scenes | coverage | isects | backend | ours fwd ms | gsplat fwd ms | fwd ratio | ours fwd+bwd ms | "
        "gsplat fwd+bwd ms | fwd+bwd ratio | issue's gsplat fwd+bwd ms | compile s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        gsr = r["gs"]
        for label, o in r["ours"].items():
            gf = f"{gsr['fwd']:.3f}" if gsr else "-"
            gb = f"{gsr['fb']:.3f}" if gsr else "-"
            rf = f"{o['fwd'] / gsr['fwd']:.2f}x" if gsr else "-"
            rb = f"{o['fb'] / gsr['fb']:.2f}x" if gsr else "-"
            ref = REFERENCE_GSPLAT_MS.get((r["n"], r["s"]))
            lines.append(
                f"| {r['n']} | {r['s']} | {r.get('cover', float('nan')):.2f} | {r['isects']} | {label} | "
                f"{o['fwd']:.3f} | {gf} | {rf} | {o['fb']:.3f} | {gb} | {rb} | {ref if ref else '-'} | "
                f"{o['compile']:.1f} |")
    lines += ["", "Floor (docs/ARCHITECTURE.md §5.1; no early stop: every intersection against its tile's 256 pixels; "
                  "~85 FLOP/pair fwd+bwd at 60 TFLOP/s FP32, bytes at 3 TB/s):", "",
              "| N | scenes | intersections | pixel-pairs | GFLOP | GB moved | FLOP time ms | memory time ms |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = r["floor"]
        lines.append(f"| {r['n']} | {r['s']} | {f['isects']} | {f['pairs']:.3g} | {f['gflop']:.1f} | "
                     f"{f['gbytes']:.2f} | {f['t_flop_ms']:.2f} | {f['t_mem_ms']:.2f} |")
    lines += ["", "Early termination (T < 1e-4) and alpha < 1/255 skips cut the pixel pairs actually evaluated, "
                  "typically 2-5x (docs/ARCHITECTURE.md §5.1), so the FLOP floor is an upper bound on the floor.", ""]
    if checks:
        lines += ["Checks:", ""] + [f"- {c}" for c in checks] + [""]
    if notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
