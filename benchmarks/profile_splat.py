"""Stage-by-stage time breakdown of the Gaussian-splatting renderer (``gem3d_jax.splat.render``).

Scenes are those of ``bench_splat``: N random Gaussians in a 0.8 m cube, 8 ring cameras per scene, 128x128,
B scenes per call; default rows (N x B) 16384x1, 16384x8, 65536x1, 65536x8, 65536x16. Buffers are sized as in
``bench_splat`` (intersections per scene and tile capacity from ``count_intersections`` + 5 %).

For each row the renderer's path (``api._render_batch`` + ``binning.bin_gaussians`` + ``tiled.raster``) is cut into
stages, each jitted on its own and run on the real intermediate arrays of that row (the output of the stage before):

  projection        vmapped ``project`` + folding scenes into views            (B*V, N) per feature
  tile rects+zkeys  tile rectangle of every (view, Gaussian), depth sort keys
  depth sort        per-view ``sort_key_val`` of the centre depths             (B*V, N)
  key generation    rank-major layout: cumsum, scatter-max, cummax, uint32 keys
  intersection sort the one flat ``sort_key_val`` over the intersection buffer (L = B x max_intersections slots)
  tile ranges       ``searchsorted`` tile bounds, list counts, overflow
  feature gather    per-intersection feature rows (F, L + PAD)
  raster fwd        the forward raster kernel (``raster.forward``; Pallas on GPU)
  output assembly   tiles -> images, + T * background
  raster bwd        cotangents of sum(rgb) + the backward raster kernel (``raster.backward``)
  grad reduction    transpose of the feature gather: scatter-add of the per-intersection rows to (view, Gaussian)
  projection bwd    (projection fwd+bwd) - (projection fwd): the VJP of ``project`` to the Gaussian parameters

and the totals measured as one program: ``render`` forward, and ``jax.grad`` of sum(rgb) w.r.t. every Gaussian
field (fwd+bwd). The sums of the stages are printed next to the totals (the gap is what fusion across stages
saves, or what per-stage dispatch and intermediate round-trips through memory add). The raster stages are also run
with the tiled XLA path (the CPU path) for comparison. The stage split is checked against ``render``: the image
and the gradient the stages compute must match ``render``'s (max |diff|, relative error printed).

Times: median of ``--reps`` calls (fewer when a call is slow: at most ``--max-s`` seconds per measurement) after
warm-up, each to ``jax.block_until_ready``; they include one dispatch per stage (~10-30 us on a GPU). The stages of
a row are compiled in parallel threads (``--compile-workers``) before anything is timed.

GPU machine (H100; ~1-2 min):
    python -m benchmarks.profile_splat --out benchmarks/logs/profile_splat_h100.md --trace /tmp/splat_trace --ncu
(``--trace`` adds, per row, the device kernels of one fwd+bwd summed from the profiler's trace to the --out file.)
CPU smoke test of the script (< 60 s; the Pallas kernel in interpret mode):
    python -m benchmarks.profile_splat --quick --out /tmp/profile_splat_quick.md
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import traceback

import numpy as np

from benchmarks._timing import T0, compile_all, log, measure  # noqa: E402

# (key, label, in the forward sum, in the fwd+bwd sum)
STAGES = [
    ("project", "projection fwd", True, True),
    ("rects", "tile rects + depth keys", True, True),
    ("depth_sort", "depth sort (B*V x N)", True, True),
    ("keygen", "key generation", True, True),
    ("sort", "intersection sort (L slots)", True, True),
    ("ranges", "tile ranges", True, True),
    ("gather", "feature gather", True, True),
    ("raster_fwd", "raster fwd kernel", True, True),
    ("assemble", "output assembly", True, True),
    ("raster_bwd", "raster bwd kernel (+ cotangents)", False, True),
    ("reduce", "grad reduction (gather transpose, scatter-add)", False, True),
    ("project_bwd", "projection bwd (fwd+bwd - fwd)", False, True),
]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="markdown file for the full table")
    p.add_argument("--quick", action="store_true", help="tiny sizes on CPU (smoke test of the script)")
    p.add_argument("--rows", default=None, help="comma list of NxB (Gaussians per scene x scenes per call); default "
                   "16384x1,16384x8,65536x1,65536x8,65536x16 (--quick: 512x2)")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--res", type=int, default=128, help="image height = width")
    p.add_argument("--reps", type=int, default=30, help="timed calls per measurement (median reported)")
    p.add_argument("--max-s", type=float, default=1.5, help="at most this many seconds of timed calls per stage")
    p.add_argument("--min-reps", type=int, default=3,
                   help="timed calls per measurement at least (0: time the first, cold call only; --quick)")
    p.add_argument("--backend", default=None,
                   help="render backend, resolved by resolve_backend (default auto: pallas on a GPU; --quick: pallas)")
    p.add_argument("--no-tiled", action="store_true", help="skip the tiled-XLA raster stages")
    p.add_argument("--interpret", action="store_true", help="Pallas kernel in interpret mode (CPU)")
    p.add_argument("--num-warps", type=int, default=8)
    p.add_argument("--chunk", type=int, default=None, help="list entries per kernel step (default 4 for the kernel)")
    p.add_argument("--unroll", type=int, default=4, help="kernel chunks per 'every pixel stopped?' test (stages only; "
                   "the one-program render keeps RasterConfig's default 4)")
    p.add_argument("--bwd-groups", type=int, default=1,
                   help="kernel-v2 experiment: partial gradient sums per tile in the backward (1, or num_warps: one "
                   "per warp; RasterConfig.bwd_groups)")
    p.add_argument("--compile-workers", type=int, default=min(8, os.cpu_count() or 1))
    p.add_argument("--budget-s", type=float, default=180.0, help="start no new row past this time")
    p.add_argument("--trace", default=None, help="write a jax.profiler trace of one fwd+bwd per row under DIR")
    p.add_argument("--ncu", action="store_true", help="print whether `ncu --version` works")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.quick:  # one small row; the Pallas kernel in interpret mode, so that its code path runs on CPU too
        a.views, a.res, a.reps, a.max_s, a.min_reps = 2, 32, 3, 0.5, 0
        a.rows = a.rows or "512x2"
        a.backend = a.backend or "pallas"
        a.interpret = a.interpret or jax_platform() != "gpu"
    a.rows = a.rows or "16384x1,16384x8,65536x1,65536x8,65536x16"
    a.backend = a.backend or "auto"
    a.rows = [tuple(int(v) for v in r.lower().split("x")) for r in a.rows.split(",") if r.strip()]
    return a


# ------------------------------------------------------------------------------------------------ helpers


def jax_platform() -> str:
    import jax

    return jax.default_backend()


def summarise_trace(log_dir: str, top: int = 12) -> list[str]:
    """Markdown lines: the events of the device lanes (processes named '/device:...', e.g. GPU kernels per stream)
    of the ``jax.profiler`` trace under ``log_dir``, summed by (lane, name), largest first; host lanes are left out
    unless there is no device lane (CPU). Reads the trace.json.gz the profiler writes (no extra tools)."""
    import collections
    import glob
    import gzip
    import json

    files = sorted(glob.glob(os.path.join(log_dir, "plugins", "profile", "*", "*.trace.json.gz")))
    if not files:
        return [f"(no trace.json.gz under {log_dir})"]
    ev = json.load(gzip.open(files[-1])).get("traceEvents", [])
    pname = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    tname = {(e["pid"], e.get("tid")): e["args"]["name"] for e in ev
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
    dev = {p for p, n in pname.items() if n.startswith("/device")}
    keep = dev or set(pname)
    tot, cnt, lane_tot = collections.Counter(), collections.Counter(), collections.Counter()
    for e in ev:
        if e.get("ph") == "X" and e.get("pid") in keep:
            lane = f"{pname.get(e['pid'], e['pid'])} {tname.get((e['pid'], e.get('tid')), e.get('tid'))}"
            tot[(lane, e["name"])] += e.get("dur", 0.0)
            cnt[(lane, e["name"])] += 1
            lane_tot[lane] += e.get("dur", 0.0)
    lines = [f"Trace `{files[-1]}`: busy time per lane (us): "
             + ", ".join(f"{k} {v:.0f}" for k, v in lane_tot.most_common(6)), "",
             "| lane | event | calls | total us |", "|---|---|---:|---:|"]
    for (lane, name), us in tot.most_common(top):
        lines.append(f"| {lane} | `{name[:90]}` | {cnt[(lane, name)]} | {us:.1f} |")
    return lines


def ncu_version() -> str:
    try:
        r = subprocess.run(["ncu", "--version"], capture_output=True, text=True, timeout=30)
        txt = (r.stdout + r.stderr).strip().splitlines()
        return f"ncu works: {txt[-1] if txt else ''}" if r.returncode == 0 else f"ncu failed (rc {r.returncode})"
    except Exception as e:
        return f"ncu unavailable ({type(e).__name__}: {e})"


# ------------------------------------------------------------------------------------------------ one row


class Row:
    """The stage functions of one (N, B) problem, with every static size the renderer would use."""

    def __init__(self, args, n: int, b: int, backend: str, chunk: int, chunk_tiled: int):
        import jax.numpy as jnp

        from benchmarks.bench_splat import BACKGROUND, make_scenes
        from envs.cameras import ring_rig
        from gem3d_jax import splat
        from gem3d_jax.splat import binning

        self.args, self.n, self.b, self.backend = args, n, b, backend
        self.H = self.W = args.res
        self.ts = 16
        self.V = args.views
        self.rig = ring_rig(self.V, self.H, self.W)
        sc = make_scenes(args.seed, b, n)
        self.g = splat.Gaussians(**{k: jnp.asarray(v) for k, v in sc.items()})
        self.bg_tuple = BACKGROUND
        self.K = jnp.broadcast_to(self.rig.K, (b,) + self.rig.K.shape)
        self.c2w = jnp.broadcast_to(self.rig.cam2world, (b,) + self.rig.cam2world.shape)
        self.bg = jnp.broadcast_to(jnp.asarray(BACKGROUND, jnp.float32), (b, 3))
        self.per_scene, self.max_int, self.cap = self._sizes()
        self.tiles_x = -(-self.W // self.ts)
        self.tiles_y = -(-self.H // self.ts)
        self.T = self.tiles_x * self.tiles_y
        self.BV = b * self.V
        self.G = self.BV * self.T
        self.L = b * self.max_int
        _, self.rank_bits = binning.key_bits(self.BV, self.T, n)
        self.chunk, self.chunk_tiled = chunk, chunk_tiled

    def _sizes(self):
        import jax

        from gem3d_jax import splat

        count = jax.jit(jax.vmap(lambda x: splat.count_intersections(x, self.rig, self.H, self.W)))
        ni, mt = count(self.g)
        per_scene = int(np.max(np.sum(np.asarray(ni), axis=1)))
        cap = int(np.max(np.asarray(mt)))
        return (per_scene, max(256, -(-int(per_scene * 1.05) // 4096) * 4096),
                max(256, -(-int(cap * 1.05) // 256) * 256))

    def cfg(self, which: str):
        from gem3d_jax.splat import raster, tiled

        pallas = which == "pallas"
        return tiled.RasterConfig(tiles_x=self.tiles_x, tiles_y=self.tiles_y, tile_size=self.ts, capacity=self.cap,
                                  chunk=self.chunk if pallas else self.chunk_tiled,
                                  backend="pallas" if pallas else "xla",
                                  interpret=self.args.interpret and pallas, num_warps=self.args.num_warps,
                                  unroll=self.args.unroll, bwd_groups=self.args.bwd_groups if pallas else 1)

    # -------------------------------------------------------------------- stage functions (pure, jittable)

    def f_project(self, g, K, c2w):
        """api._render_batch's projection and fold (B, F, V, N) -> (F, B*V, N)."""
        import jax
        import jax.numpy as jnp

        from gem3d_jax.splat.projection import project

        proj = jax.vmap(lambda gg, k, c: project(gg, k, c, self.H, self.W))(g, K, c2w)
        N, BV = proj.feats.shape[-1], self.BV
        feats = jnp.moveaxis(proj.feats, 0, 1).reshape(-1, BV, N).astype(jnp.float32)
        radius = jnp.moveaxis(proj.radius, 0, 1).reshape(2, BV, N)
        return feats, radius, proj.valid.reshape(BV, N)

    def f_rects(self, feats, radius, valid):
        import jax.numpy as jnp
        from jax import lax

        from gem3d_jax.splat import binning
        from gem3d_jax.splat.projection import Projected

        tx0, tx1, ty0, _, cnt = binning.tile_rects(Projected(feats, radius, valid), self.H, self.W, self.ts)
        zbits = lax.bitcast_convert_type(lax.stop_gradient(feats)[9].astype(jnp.float32), jnp.uint32)
        zkey = jnp.where(valid, zbits, jnp.uint32(0xFFFFFFFF))
        return tx0, ty0, tx1 - tx0, cnt, zkey

    def f_depth_sort(self, zkey):
        import jax.numpy as jnp
        from jax import lax

        V, N = zkey.shape
        iota = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (V, N))
        return (lax.sort_key_val(zkey, iota, dimension=1)[1],)

    def f_keygen(self, cnt, tx0, ty0, wx, order):
        """binning.bin_gaussians from the depth order to the (key, value) pairs of the intersection sort."""
        import jax.numpy as jnp
        from jax import lax

        V, N = cnt.shape
        L, T, G, rb = self.L, self.T, self.G, self.rank_bits
        order_t = order.T.reshape(-1)
        view_j = jnp.tile(jnp.arange(V, dtype=jnp.int32), N)
        take = lambda a: a[view_j, order_t]  # noqa: E731
        c_j, tx0_j, ty0_j, wx_j = take(cnt), take(tx0), take(ty0), take(wx)
        end_j = jnp.cumsum(c_j)
        start_j = end_j - c_j
        total = end_j[-1]
        marker = jnp.full((L,), -1, jnp.int32)
        marker = marker.at[jnp.where(c_j > 0, start_j, L)].max(jnp.arange(N * V, dtype=jnp.int32), mode="drop")
        owner = lax.cummax(marker, axis=0)
        slot = jnp.arange(L, dtype=jnp.int32)
        live = (slot < total) & (owner >= 0)
        own = jnp.maximum(owner, 0)
        local = slot - start_j[own]
        w_own = jnp.maximum(wx_j[own], 1)
        tile_x = tx0_j[own] + local % w_own
        tile_y = ty0_j[own] + local // w_own
        v_own = own % V
        r_own = own // V
        g_own = v_own * T + tile_y * self.tiles_x + tile_x
        key = jnp.where(live, (g_own.astype(jnp.uint32) << rb) | r_own.astype(jnp.uint32), jnp.uint32(G) << rb)
        val = jnp.where(live, v_own * N + order_t[own], V * N)
        return key, val, c_j, end_j

    def f_sort(self, key, val):
        from jax import lax

        return tuple(lax.sort_key_val(key, val))

    def f_ranges(self, skey, c_j, end_j):
        import jax.numpy as jnp

        G, V, T, L, rb = self.G, self.BV, self.T, self.L, self.rank_bits
        N = c_j.shape[0] // V
        bounds = jnp.searchsorted(skey, jnp.arange(G + 1, dtype=jnp.uint32) << rb).astype(jnp.int32)
        start = bounds[:-1]
        full = bounds[1:] - bounds[:-1]
        count = jnp.minimum(full, self.cap)
        tile_of = (skey >> rb).astype(jnp.int32)
        dropped_buf = jnp.clip(end_j - L, 0, c_j).reshape(N, V).sum(0)
        dropped_tile = (full - count).reshape(V, T).sum(1)
        overflow = (dropped_buf + dropped_tile).astype(jnp.int32)
        max_count = full.reshape(V, T).max(1).astype(jnp.int32)
        wanted = c_j.reshape(N, V).sum(0).astype(jnp.int32)
        return start, count, tile_of, overflow, max_count, wanted

    def f_gather(self, feats, sval):
        import jax.numpy as jnp

        from gem3d_jax.splat import binning

        F, V, N = feats.shape
        out = feats.reshape(F, V * N).at[:, sval].get(mode="fill", fill_value=0.0)
        return (jnp.pad(out, ((0, 0), (0, binning.PAD))),)

    def f_raster_fwd(self, which):
        from gem3d_jax.splat import raster, tiled

        cfg = self.cfg(which)
        return lambda bfeats, start, count: tuple(raster.forward(cfg, bfeats, start, count))

    def f_assemble(self, C, D, T, bg):
        import jax.numpy as jnp

        from gem3d_jax.splat import raster, tiled

        cfg, BV, B, V = self.cfg("pallas"), self.BV, self.b, self.V
        C = tiled.tiles_to_images(jnp.moveaxis(C, 0, -1), BV, cfg, self.H, self.W)
        D = tiled.tiles_to_images(D, BV, cfg, self.H, self.W)
        T = tiled.tiles_to_images(T, BV, cfg, self.H, self.W)
        split = lambda x: x.reshape((B, V) + x.shape[1:])  # noqa: E731
        C, D, T = split(C), split(D), split(T)
        return C + T[..., None] * bg[:, None, None, None, :], 1.0 - T, D

    def f_raster_bwd(self, which):
        """Cotangents of loss = sum(rgb) at the tiles (vC = 1, vD = 0, vT = sum(background) of the tile's scene),
        then exactly ``tiled._raster_bwd``: G = C . vC + D vD and the backward kernel."""
        import jax.numpy as jnp

        from gem3d_jax.splat import raster, tiled

        cfg = self.cfg(which)
        per_scene = self.V * self.T

        def f(bfeats, start, count, tile_of, C, D, T, bg):
            vC = jnp.ones_like(C)
            vD = jnp.zeros_like(D)
            vT = jnp.repeat(jnp.sum(bg, axis=-1), per_scene)[:, None] * jnp.ones_like(T)
            G_tot = jnp.sum(C * vC, axis=0) + D * vD
            cot = (vC[0], vC[1], vC[2], vD, G_tot, T * vT)
            return (raster.backward(cfg, bfeats, start, count, tile_of, cot),)

        return f

    def f_reduce(self, feats, sval, dbfeats):
        import jax

        _, vjp = jax.vjp(lambda f: self.f_gather(f, sval)[0], feats)
        return vjp(dbfeats)

    def f_project_fb(self, g, K, c2w, dfeats):
        import jax

        _, vjp = jax.vjp(lambda gg: self.f_project(gg, K, c2w)[0], g)
        return vjp(dfeats)

    def render_kw(self, backend):
        return dict(backend=backend, tile_capacity=self.cap, max_intersections=self.max_int,
                    chunk=self.chunk if backend == "pallas" else self.chunk_tiled, num_warps=self.args.num_warps,
                    interpret=self.args.interpret and backend == "pallas",
                    bwd_groups=self.args.bwd_groups if backend == "pallas" else 1)

    def f_render_fwd(self, g):
        from gem3d_jax import splat

        o = splat.render(g, self.rig, self.H, self.W, self.bg_tuple, **self.render_kw(self.backend))
        return o.rgb, o.overflow, o.num_intersections

    def f_render_fb(self, g):
        import jax
        import jax.numpy as jnp

        from gem3d_jax import splat

        kw = self.render_kw(self.backend)
        return (jax.grad(lambda x: jnp.sum(splat.render(x, self.rig, self.H, self.W, self.bg_tuple, **kw).rgb))(g),)

    def graph(self, with_tiled: bool):
        """(name, function, input names, output names) in execution order."""
        b = self.backend
        st = [
            ("project", self.f_project, ("g", "K", "c2w"), ("pfeats", "pradius", "pvalid")),
            ("rects", self.f_rects, ("pfeats", "pradius", "pvalid"), ("tx0", "ty0", "wx", "cnt", "zkey")),
            ("depth_sort", self.f_depth_sort, ("zkey",), ("order",)),
            ("keygen", self.f_keygen, ("cnt", "tx0", "ty0", "wx", "order"), ("key", "val", "c_j", "end_j")),
            ("sort", self.f_sort, ("key", "val"), ("skey", "sval")),
            ("ranges", self.f_ranges, ("skey", "c_j", "end_j"),
             ("start", "count", "tile_of", "overflow", "max_count", "wanted")),
            ("gather", self.f_gather, ("pfeats", "sval"), ("bfeats",)),
            ("raster_fwd", self.f_raster_fwd(b), ("bfeats", "start", "count"), ("C", "D", "T")),
            ("assemble", self.f_assemble, ("C", "D", "T", "bg"), ("rgb", "alpha", "depth")),
            ("raster_bwd", self.f_raster_bwd(b), ("bfeats", "start", "count", "tile_of", "C", "D", "T", "bg"),
             ("dbfeats",)),
            ("reduce", self.f_reduce, ("pfeats", "sval", "dbfeats"), ("dpfeats",)),
            ("project_fb", self.f_project_fb, ("g", "K", "c2w", "dpfeats"), ("dg",)),
            ("render_fwd", self.f_render_fwd, ("g",), ("rgb_ref", "overflow_ref", "isects_ref")),
            ("render_fb", self.f_render_fb, ("g",), ("dg_ref",)),
        ]
        if with_tiled:
            st += [
                ("raster_fwd_tiled", self.f_raster_fwd("tiled"), ("bfeats", "start", "count"), ("Ct", "Dt", "Tt")),
                ("raster_bwd_tiled", self.f_raster_bwd("tiled"),
                 ("bfeats", "start", "count", "tile_of", "Ct", "Dt", "Tt", "bg"), ("dbt",)),
            ]
        return st


def run_row(args, row: Row, with_tiled: bool) -> dict:
    import jax

    env = dict(g=row.g, K=row.K, c2w=row.c2w, bg=row.bg)
    graph = row.graph(with_tiled)
    # 1. abstract shapes of every intermediate, and each stage lowered on them
    aenv = {k: jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), v) for k, v in env.items()}
    lowered = {}
    t = time.perf_counter()
    for name, fn, ins, outs in graph:
        try:  # trace once: the lowered program gives the output shapes too
            lowered[name] = jax.jit(fn).lower(*[aenv[k] for k in ins])
            aenv.update(zip(outs, lowered[name].out_info))
        except Exception as e:
            log(f"  {name}: lowering failed: {type(e).__name__}: {str(e)[:300]}")
            raise
    lower_s = time.perf_counter() - t
    t = time.perf_counter()
    compiled = compile_all(lowered, args.compile_workers)
    compile_wall = time.perf_counter() - t
    log(f"  lowered {len(lowered)} stages in {lower_s:.1f} s, compiled in {compile_wall:.1f} s "
        f"({args.compile_workers} threads)")
    # 2. run in order on the real arrays, then time each stage on its real inputs
    res = dict(times={}, reps={}, compile_s={}, errors={})
    for name, fn, ins, outs in graph:
        c, cs = compiled[name]
        res["compile_s"][name] = cs
        if isinstance(c, Exception):
            res["errors"][name] = f"{type(c).__name__}: {str(c)[:300]}"
            log(f"  {name}: compile failed: {res['errors'][name]}")
            continue
        xs = [env[k] for k in ins]
        try:
            t = time.perf_counter()
            env.update(zip(outs, jax.block_until_ready(c(*xs))))
            cold = (time.perf_counter() - t) * 1e3
            # --quick (min_reps 0): the first (cold) call is the measurement
            ms, n = measure(c, xs, args.reps, args.max_s, args.min_reps) if args.min_reps else (cold, 1)
        except Exception as e:
            res["errors"][name] = f"{type(e).__name__}: {str(e)[:300]}"
            log(f"  {name}: run failed: {res['errors'][name]}")
            continue
        res["times"][name], res["reps"][name] = ms, n
    tm = res["times"]
    if "project_fb" in tm and "project" in tm:
        tm["project_bwd"] = max(tm["project_fb"] - tm["project"], 0.0)
    # 3. facts and checks
    if "wanted" in env:
        res["isects"] = int(np.sum(np.asarray(env["wanted"])))
        res["overflow"] = int(np.sum(np.asarray(env["overflow"])))
    if "rgb" in env and "rgb_ref" in env:
        res["rgb_diff"] = float(np.max(np.abs(np.asarray(env["rgb"]) - np.asarray(env["rgb_ref"]))))
    if "dg" in env and "dg_ref" in env:
        res["grad_rel"] = max(
            float(np.linalg.norm(np.asarray(a) - np.asarray(r)) / (np.linalg.norm(np.asarray(r)) + 1e-30))
            for a, r in zip(jax.tree_util.tree_leaves(env["dg"]), jax.tree_util.tree_leaves(env["dg_ref"])))
    if "Ct" in env and "C" in env:
        res["tiled_vs_kernel"] = float(np.max(np.abs(np.asarray(env["Ct"]) - np.asarray(env["C"]))))
    res["compile_wall"] = compile_wall
    if args.trace and "render_fb" in compiled and not isinstance(compiled["render_fb"][0], Exception):
        d = os.path.join(args.trace, f"N{row.n}_B{row.b}")
        try:
            with jax.profiler.trace(d):
                jax.block_until_ready(compiled["render_fb"][0](row.g))
            res["trace"] = d
            res["trace_summary"] = summarise_trace(d)
        except Exception as e:
            res["trace"] = f"failed ({type(e).__name__}: {str(e)[:150]})"
    return res


# ------------------------------------------------------------------------------------------------ report


def sums(r: dict) -> tuple[float | None, float | None]:
    tm = r["times"]
    fwd = [tm.get(k) for k, _, f, _ in STAGES if f]
    fb = [tm.get(k) for k, _, _, b in STAGES if b]
    return (sum(fwd) if None not in fwd else None), (sum(fb) if None not in fb else None)


def table(args, rows: list, meta: dict, full: bool) -> str:
    import jax

    def ms(x):
        return "-" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.2f}")

    heads = [f"{r['n']}x{r['b']}" for r in rows]
    lines = [f"## Splat stage breakdown ({meta['device']}, jax {jax.__version__}, backend {meta['backend']})", ""]
    if full:
        lines += [f"Command: `python -m benchmarks.profile_splat {' '.join(sys.argv[1:])}`. Rows: N Gaussians x B "
                  f"scenes, {args.views} ring cameras per scene, {args.res}x{args.res}, tile 16, chunk "
                  f"{meta['chunk']} (kernel; {args.num_warps} warps, unroll {args.unroll}, backward groups "
                  f"{args.bwd_groups}) / {meta['chunk_tiled']} (tiled XLA). Milliseconds, median of up to "
                  f"{args.reps} calls (at most {args.max_s} s per stage), each stage jitted alone on the real "
                  "intermediate arrays of its row.", ""]
    lines += ["| stage | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(rows)]

    def add(label, vals):
        lines.append(f"| {label} | " + " | ".join(vals) + " |")

    for key, label, _, _ in STAGES:
        add(label, [ms(r["times"].get(key)) for r in rows])
    s = [sums(r) for r in rows]
    add("**sum of fwd stages**", [ms(x[0]) for x in s])
    add("**render fwd (one program)**", [ms(r["times"].get("render_fwd")) for r in rows])
    add("**sum of fwd+bwd stages**", [ms(x[1]) for x in s])
    add("**render fwd+bwd (one program)**", [ms(r["times"].get("render_fb")) for r in rows])
    if any("raster_fwd_tiled" in r["times"] for r in rows):
        add("raster fwd, tiled XLA", [ms(r["times"].get("raster_fwd_tiled")) for r in rows])
        add("raster bwd, tiled XLA", [ms(r["times"].get("raster_bwd_tiled")) for r in rows])
    add("(one empty jitted call, for scale)", [ms(meta.get("dispatch"))] * len(rows))
    add("intersections", [str(r.get("isects", "-")) for r in rows])
    add("sort size L (slots)", [str(r["L"]) for r in rows])
    add("depth sort size", [f"{r['BV']}x{r['n']}" for r in rows])
    if full:
        add("tile capacity", [str(r["cap"]) for r in rows])
        add("overflow", [str(r.get("overflow", "-")) for r in rows])
        add("fwd+bwd / sum of stages", [f"{r['times']['render_fb'] / x[1]:.2f}" if x[1] and "render_fb" in r["times"]
                                        else "-" for r, x in zip(rows, s)])
        lines += ["", "Share of the sum of fwd+bwd stages (%):", "",
                  "| stage | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(rows)]
        for key, label, _, inb in STAGES:
            if inb:
                add(label, [f"{100 * r['times'][key] / x[1]:.1f}" if x[1] and key in r["times"] else "-"
                            for r, x in zip(rows, s)])
        lines += ["", "Compile seconds per stage (parallel threads; wall per row in the last line):", "",
                  "| stage | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(rows)]
        names = [n for n in rows[0]["compile_s"]] if rows else []
        for n in names:
            add(n, [f"{r['compile_s'].get(n, float('nan')):.1f}" for r in rows])
        add("wall", [f"{r['compile_wall']:.1f}" for r in rows])
        lines += ["", "Checks (stage split vs `render`, same row):", ""]
        for r in rows:
            lines.append(f"- {r['n']}x{r['b']}: rgb max |diff| {r.get('rgb_diff', float('nan')):.2e}, gradient "
                         f"max relative error over fields {r.get('grad_rel', float('nan')):.2e}"
                         + (f", tiled vs kernel raster C max |diff| {r['tiled_vs_kernel']:.2e}"
                            if "tiled_vs_kernel" in r else "")
                         + (f", trace {r['trace']}" if "trace" in r else ""))
        for r in rows:
            if r.get("trace_summary"):
                lines += ["", f"Device events of one fwd+bwd, {r['n']}x{r['b']} (jax.profiler):", ""]
                lines += r["trace_summary"]
    notes = list(meta["notes"]) + [f"{r['n']}x{r['b']} {k}: {v}" for r in rows for k, v in r["errors"].items()]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    from gem3d_jax import splat

    device = str(jax.devices()[0].device_kind)
    log(f"jax {jax.__version__}, {jax.default_backend()}, devices {jax.devices()}")
    notes = []
    if args.ncu:
        notes.append(ncu_version())
        log(notes[-1])
    backend = splat.resolve_backend(args.backend, interpret=args.interpret, num_warps=args.num_warps)
    if args.backend in ("auto", "pallas") and backend != "pallas":
        from gem3d_jax.splat import api as splat_api, pallas_gpu

        why = pallas_gpu.import_error() or (splat_api.probe_pallas() if jax.default_backend() == "gpu" else
                                             f"platform {jax.default_backend()!r}")
        notes.append(f"backend {args.backend!r} resolved to {backend!r} ({why})")
    chunk = (args.chunk or 4) if backend == "pallas" else (64 if jax.default_backend() == "gpu" else 32)
    chunk_tiled = 64 if jax.default_backend() == "gpu" else 32
    with_tiled = not args.no_tiled and backend != "tiled"
    log(f"backend {backend!r} (requested {args.backend!r}), chunk {chunk}, "
        f"tiled stages {'on' if with_tiled else 'off'}")
    meta = dict(device=device, backend=backend + (" (interpret)" if args.interpret and backend == "pallas" else ""),
                chunk=chunk, chunk_tiled=chunk_tiled, notes=notes)
    # the cost of one call of a trivial jitted program: what each separately timed stage pays on top of its work
    import jax.numpy as jnp

    tiny = jax.jit(lambda x: x + 1.0)
    xs = [jnp.zeros((8,), jnp.float32)]
    jax.block_until_ready(tiny(*xs))
    meta["dispatch"] = measure(tiny, xs, 200, 0.5)[0]
    log(f"dispatch + sync of an empty program: {meta['dispatch'] * 1e3:.1f} us")
    rows = []
    for n, b in args.rows:
        if time.perf_counter() - T0 > args.budget_s:
            notes.append(f"{n}x{b}: skipped (time budget {args.budget_s:.0f} s)")
            log(notes[-1])
            continue
        log(f"row N={n} B={b}")
        try:
            row = Row(args, n, b, backend, chunk, chunk_tiled)
            r = run_row(args, row, with_tiled)
        except Exception as e:
            notes.append(f"{n}x{b}: failed: {type(e).__name__}: {str(e)[:300]}")
            log(notes[-1])
            traceback.print_exc()
            continue
        r.update(n=n, b=b, L=row.L, BV=row.BV, cap=row.cap)
        rows.append(r)
        f, fb = sums(r)
        tm = r["times"]
        log(f"  isects {r.get('isects')}, L {row.L}, cap {row.cap}: sum fwd {f}, render fwd {tm.get('render_fwd')}, "
            f"sum fwd+bwd {fb}, render fwd+bwd {tm.get('render_fb')} ms; rgb diff {r.get('rgb_diff')}, "
            f"grad rel {r.get('grad_rel')}")
        if args.out:  # keep what is done if the command is cut off
            with open(args.out, "w") as fh:
                fh.write(table(args, rows, meta, full=True))
    print(table(args, rows, meta, full=False), flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table(args, rows, meta, full=True))
        log(f"wrote {args.out}")
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
