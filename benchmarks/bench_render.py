"""Rendered views/s of the JAX ray caster (envs/render/) against two peers measured in the same run.

Workload: a tabletop scene of 34 geoms (table, legs, floor, a gripper, boxes, spheres, capsules,
cylinders, ellipsoids, convex meshes, a tray) with free objects at a random pose per scene, 8 views
of 128x128 per scene (the supervision ring), RGB + metric depth + segmentation.

Peers (views/s and our ratio against them):
  (a) MuJoCo's OpenGL renderer (``mujoco.Renderer`` via envs/gl_reference.py, shadows and
      multisampling off), one scene at a time as it works; RGB, depth and segmentation are three
      passes for it, so both 'RGB only' and 'RGB+depth+seg' are reported. Skipped where OpenGL
      (EGL) is unavailable.
  (b) ``mjx.ray`` vmapped over every pixel of every view and scene (depth and geom id only, no
      normals or shading; it cannot see cylinders), in chunks of scenes (``lax.map``) so that its
      (rays x geoms) intermediates fit in memory.

Compile time (lower + compile) is reported separately from run time (median of ``--repeats`` calls,
each ending in ``block_until_ready``).

    python benchmarks/bench_render.py --quick                       # CPU smoke run (seconds)
    python benchmarks/bench_render.py --sizes 1,64,1024 --out r.md  # the issue's sizes
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs import cameras  # noqa: E402
from envs.render import RayCaster  # noqa: E402


def tabletop_xml(seed: int = 0) -> str:
    """A ~30-geom tabletop scene: every object on a free joint; specular off, shadows off (see module doc)."""
    rng = np.random.default_rng(seed)

    def col():
        c = rng.uniform(0.15, 0.95, 3)
        return f"{c[0]:.2f} {c[1]:.2f} {c[2]:.2f} 1"

    objs, meshes = [], []

    def body(geom: str, z: float) -> None:
        objs.append(f'<body pos="0 0 {z:.3f}"><freejoint/>{geom}</body>')

    for _ in range(6):
        s = rng.uniform(0.015, 0.03)
        body(f'<geom type="box" size="{s:.3f} {s:.3f} {s:.3f}" rgba="{col()}" material="m"/>', s)
    for _ in range(3):
        r = rng.uniform(0.015, 0.03)
        body(f'<geom type="sphere" size="{r:.3f}" rgba="{col()}" material="m"/>', r)
    for _ in range(3):
        r = rng.uniform(0.01, 0.02)
        body(f'<geom type="capsule" size="{r:.3f} 0.03" euler="0 90 0" rgba="{col()}" material="m"/>', r)
    for _ in range(3):
        r, h = rng.uniform(0.015, 0.03), rng.uniform(0.02, 0.05)
        body(f'<geom type="cylinder" size="{r:.3f} {h:.3f}" rgba="{col()}" material="m"/>', h)
    for _ in range(2):
        body(f'<geom type="ellipsoid" size="0.03 0.02 0.015" rgba="{col()}" material="m"/>', 0.015)
    for i in range(3):
        pts = rng.normal(size=(10, 3))
        pts = 0.025 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
        meshes.append(f'<mesh name="rock{i}" vertex="{" ".join(f"{v:.4f}" for v in pts.ravel())}"/>')
        body(f'<geom type="mesh" mesh="rock{i}" rgba="{col()}" material="m"/>', 0.025)
    tray = "".join(
        f'<geom type="box" size="{sx} {sy} {sz}" pos="{x + 0.15} {y - 0.15} {sz}" rgba="0.6 0.4 0.2 1" material="m"/>'
        for (x, y, sx, sy, sz) in [(0, 0, 0.08, 0.06, 0.003), (0.08, 0, 0.004, 0.06, 0.015),
                                   (-0.08, 0, 0.004, 0.06, 0.015), (0, 0.06, 0.08, 0.004, 0.015),
                                   (0, -0.06, 0.08, 0.004, 0.015)]
    )
    legs = "".join(
        f'<geom type="box" size="0.025 0.025 0.35" pos="{sx * 0.5} {sy * 0.7} -0.40" rgba="0.4 0.3 0.2 1" '
        'material="m"/>'
        for sx in (-1, 1) for sy in (-1, 1)
    )
    gripper = (
        '<body pos="0 0 0.3"><geom type="box" size="0.02 0.1 0.025" rgba="0.9 0.9 0.9 1" material="m"/>'
        '<geom type="box" size="0.01 0.01 0.04" pos="0 0.04 -0.06" rgba="0.3 0.3 0.3 1" material="m"/>'
        '<geom type="box" size="0.01 0.01 0.04" pos="0 -0.04 -0.06" rgba="0.3 0.3 0.3 1" material="m"/></body>'
    )
    return f"""<mujoco model="bench_tabletop">
<visual><quality shadowsize="0" offsamples="0"/>
  <headlight ambient="0.25 0.25 0.25" diffuse="0.4 0.4 0.4" specular="0 0 0"/></visual>
<asset><material name="m" specular="0"/>{"".join(meshes)}</asset>
<worldbody>
<light type="directional" dir="0.2 0.3 -1" diffuse="0.4 0.4 0.4" specular="0 0 0" castshadow="false"/>
<light type="spot" pos="0.3 -0.3 1.5" dir="-0.2 0.2 -1" diffuse="0.3 0.3 0.3" specular="0 0 0" castshadow="false"
       cutoff="60"/>
<geom name="floor" type="plane" size="0 0 0.1" pos="0 0 -0.75" rgba="0.5 0.55 0.6 1" material="m"/>
<geom name="table" type="box" size="0.55 0.75 0.025" pos="0 0 -0.025" rgba="0.7 0.6 0.5 1" material="m"/>
{legs}{gripper}{"".join(objs)}{tray}
</worldbody></mujoco>"""


def scene_poses(m: mujoco.MjModel, n: int, seed: int = 0):
    """(n, ngeom, 3) positions and (n, ngeom, 9) rotations: free objects at random xy and yaw per scene."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    xpos, xmat, datas = [], [], []
    for _ in range(n):
        q = m.qpos0.copy()
        for j in range(m.njnt):
            a = m.jnt_qposadr[j]
            q[a : a + 2] = rng.uniform(-0.28, 0.28, 2)
            yaw = rng.uniform(0, 2 * math.pi)
            q[a + 3 : a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.copy())
        datas.append(q)
    return np.stack(xpos).astype(np.float32), np.stack(xmat).astype(np.float32), np.stack(datas)


def timed(fn, *args, repeats: int):
    """(compile seconds, median run seconds, median process CPU seconds, output) of jax.jit(fn)(*args).

    The process CPU time (all threads) is what a call costs on a machine shared with other jobs, where
    wall-clock times are inflated; on GPU it is only the host's share and is not reported."""
    t0 = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(exe(*args))  # warm-up
    runs, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(exe(*args))
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return compile_s, statistics.median(runs), statistics.median(cpu), out


def ours_fn(caster: RayCaster, res: int):
    """f(xpos, xmat, K, cam2world): the rig is an argument (not a constant XLA could fold), shared by the scenes."""

    def f(xpos, xmat, K, c2w):
        rig = cameras.Rig(K=K, cam2world=c2w)
        return jax.vmap(lambda p, r: caster.render(p, r, rig, res, res))(xpos, xmat)

    return f


def mjx_ray_fn(m: mujoco.MjModel, rig, res: int, chunk: int):
    """(f(xpos, xmat, eyes, dirs, zscale), (eyes, dirs, zscale)): depth (z) and geom id of every pixel via
    mjx.ray, vmapped over pixels, views and the scenes of a chunk. The rays are arguments, not constants."""
    import copy

    from mujoco import mjx

    m = copy.copy(m)
    m.geom_contype[:] = 0  # rendering only: MJX-JAX refuses some collision pairs (e.g. cylinder-box)
    m.geom_conaffinity[:] = 0
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)
    K = np.asarray(rig.K, np.float64)
    c2w = np.asarray(rig.cam2world, np.float64)
    jj, ii = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5)
    pix = np.stack([jj, ii, np.ones_like(jj)], -1)  # (H,W,3)
    cam = np.einsum("vij,hwj->vhwi", np.linalg.inv(K), pix)  # camera-frame ray, z = 1
    world = np.einsum("vij,vhwj->vhwi", c2w[:, :3, :3], cam)
    norm = np.linalg.norm(world, axis=-1, keepdims=True)
    dirs = jnp.asarray(world / norm, jnp.float32)  # unit directions (V,H,W,3)
    zscale = jnp.asarray(1.0 / norm[..., 0], jnp.float32)  # distance -> z-depth
    eyes = jnp.asarray(c2w[:, :3, 3], jnp.float32)
    groups = (1, 1, 1, 0, 0, 0)

    def f(xpos, xmat, eyes, dirs, zscale):
        def one_scene(xp, xm):
            d = dx.replace(geom_xpos=xp, geom_xmat=xm.reshape(-1, 3, 3))

            def one_view(eye, dv, zs):
                dist, gid = jax.vmap(jax.vmap(lambda v: mjx.ray(mx, d, eye, v, geomgroup=groups)))(dv)
                return jnp.where(dist >= 0, dist * zs, 0.0), gid

            return jax.vmap(one_view)(eyes, dirs, zscale)

        return jax.lax.map(lambda a: one_scene(*a), (xpos, xmat), batch_size=min(chunk, xpos.shape[0]))

    return f, (eyes, dirs, zscale)


def gl_rates(m: mujoco.MjModel, qpos: np.ndarray, rig, res: int, repeats: int):
    """(rgb views/s, rgb+depth+seg views/s) of mujoco.Renderer, or None if OpenGL is unavailable."""
    try:
        from envs.gl_reference import GLRenderer

        r = GLRenderer(m, res, res)
    except Exception as e:  # no EGL / no GPU driver for GL
        print(f"# MuJoCo OpenGL renderer unavailable ({type(e).__name__}: {e}); skipping that peer")
        return None
    d = mujoco.MjData(m)
    n = min(len(qpos), 8)
    try:
        d.qpos[:] = qpos[0]
        mujoco.mj_kinematics(m, d)
        r.render(d, rig)  # warm-up
        rates_rgb, rates_all, cpu_all = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for s in range(n):
                d.qpos[:] = qpos[s]
                mujoco.mj_kinematics(m, d)
                r.render_rgb(d, rig)
            t1, c1 = time.perf_counter(), time.process_time()
            for s in range(n):
                d.qpos[:] = qpos[s]
                mujoco.mj_kinematics(m, d)
                r.render(d, rig)
            t2, c2 = time.perf_counter(), time.process_time()
            rates_rgb.append(n * rig.num_views / (t1 - t0))
            rates_all.append(n * rig.num_views / (t2 - t1))
            cpu_all.append((c2 - c1) / (n * rig.num_views))
    finally:
        r.close()
    return statistics.median(rates_rgb), statistics.median(rates_all), statistics.median(cpu_all)


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,64,1024", help="comma-separated numbers of scenes")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--mjcf", default=None, help="render this MJCF file instead of the built-in tabletop")
    ap.add_argument("--no-mjx-ray", action="store_true", help="skip the mjx.ray peer")
    ap.add_argument("--no-gl", action="store_true", help="skip the OpenGL peer")
    ap.add_argument("--mjx-max-scenes", type=int, default=None,
                    help="largest batch for the mjx.ray peer (default: all on GPU, 8 on CPU, where it is slow)")
    ap.add_argument("--mjx-chunk", type=int, default=16, help="scenes per mjx.ray chunk (memory)")
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: sizes 1,2, 64x64, 2 repeats")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    a = ap.parse_args(argv)
    if a.quick:
        a.sizes, a.res, a.repeats = "1,2", 64, 2
    sizes = [int(s) for s in a.sizes.split(",")]
    backend = jax.default_backend()
    dev = jax.devices()[0]
    mjx_max = a.mjx_max_scenes if a.mjx_max_scenes is not None else (max(sizes) if backend == "gpu" else 8)

    m = (mujoco.MjModel.from_xml_path(a.mjcf) if a.mjcf else mujoco.MjModel.from_xml_string(tabletop_xml()))
    if a.res > m.vis.global_.offwidth or a.res > m.vis.global_.offheight:
        m.vis.global_.offwidth = m.vis.global_.offheight = max(a.res, 640)
    caster = RayCaster(m)
    rig = cameras.surround_rig(a.res, a.res, a.views)
    xpos_all, xmat_all, qpos_all = scene_poses(m, max(sizes))

    gl = None if a.no_gl else gl_rates(m, qpos_all, rig, a.res, max(2, a.repeats // 2))
    header = (
        f"device: {dev.device_kind} ({backend}); jax {jax.__version__}, mujoco {mujoco.__version__}, python "
        f"{platform.python_version()}; scene: {m.ngeom} geoms ({caster}); {a.views} views x {a.res}x{a.res}, "
        f"rgb+depth+seg; median of {a.repeats} runs"
    )
    rows = [
        "| scenes | views | ours compile s | ours ms/call | ours views/s | mjx.ray compile s | mjx.ray views/s "
        "| ours / mjx.ray | GL rgb views/s | GL rgb+depth+seg views/s | ours / GL(rgb+d+seg) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("#", header, flush=True)
    cpu_rows = []
    for S in sizes:
        xpos, xmat = jnp.asarray(xpos_all[:S]), jnp.asarray(xmat_all[:S])
        V = S * a.views
        c_s, r_s, cpu_s, out = timed(ours_fn(caster, a.res), xpos, xmat, rig.K, rig.cam2world, repeats=a.repeats)
        ours_rate = V / r_s
        if backend == "cpu":
            cpu_rows.append((S, cpu_s / V))
        ray_c, ray_rate, ratio_ray = "-", "-", "-"
        if not a.no_mjx_ray and S <= mjx_max:
            ray_f, rays = mjx_ray_fn(m, rig, a.res, a.mjx_chunk)
            rc_s, rr_s, _, (rdep, rid) = timed(ray_f, xpos, xmat, *rays, repeats=max(1, min(a.repeats, 3)))
            ray_c, ray_rate, ratio_ray = f"{rc_s:.1f}", f"{V / rr_s:,.0f}", f"{ours_rate / (V / rr_s):.2f}"
            if S == sizes[0]:  # sanity: same geometry (mjx.ray cannot see cylinders)
                ok = (np.asarray(rid) == np.asarray(out.seg)) | (np.asarray(rid) < 0)
                print(f"# agreement with mjx.ray geom ids where it hits: {ok.mean():.4f}", flush=True)
        gl_rgb, gl_all, ratio_gl = ("-", "-", "-") if gl is None else (
            f"{gl[0]:,.0f}", f"{gl[1]:,.0f}", f"{ours_rate / gl[1]:.2f}")
        row = (f"| {S} | {V} | {c_s:.1f} | {r_s * 1e3:.1f} | {ours_rate:,.0f} | {ray_c} | {ray_rate} | {ratio_ray} "
               f"| {gl_rgb} | {gl_all} | {ratio_gl} |")
        rows.append(row)
        print(row, flush=True)
    extra = []
    if cpu_rows:  # CPU time per view: robust to other jobs sharing the machine
        extra = ["", "Process CPU time per view (all threads; robust when the machine is shared):", "",
                 "| scenes | ours CPU ms/view | GL rgb+depth+seg CPU ms/view | GL / ours |", "|---|---|---|---|"]
        for S, c in cpu_rows:
            g = "-" if gl is None else f"{gl[2] * 1e3:.2f}"
            rat = "-" if gl is None else f"{gl[2] / c:.2f}"
            extra.append(f"| {S} | {c * 1e3:.2f} | {g} | {rat} |")
    table = "\n".join([f"{header}", "", *rows, *extra, ""])
    print(table)
    if a.out:
        with open(a.out, "w") as f:
            f.write(table)
    return table


if __name__ == "__main__":
    main()
