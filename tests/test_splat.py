"""Tests of gem3d_jax.splat: hand-computed cases, tiled vs dense, gradients, overflow, vmap, recompiles,
the Pallas kernel in interpret mode and its Triton lowering (CPU only)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.cameras import ring_rig
from gem3d_jax import splat
from gem3d_jax.geometry import Rig
from gem3d_jax.splat import api, pallas_gpu
from gem3d_jax.splat.projection import sh_to_rgb
from gem3d_jax.splat.types import SH_C0, SH_C1, Gaussians

FIELDS = ("means", "quats", "scales", "opacities", "colors")


# ----------------------------------------------------------------------------------------------- helpers


def _axis_rig(height: int, width: int, f: float = 40.0) -> Rig:
    """One camera at the world origin looking along +z (camera axes = world axes), centred principal point."""
    K = np.array([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]], np.float32)
    return Rig(K=jnp.asarray(K), cam2world=jnp.eye(4, dtype=jnp.float32)[None])


def _gaussians(means, scales, opac, colors, quats=None) -> Gaussians:
    means = np.asarray(means, np.float64)
    n = len(means)
    quats = np.tile([1.0, 0, 0, 0], (n, 1)) if quats is None else quats
    scales = np.broadcast_to(np.asarray(scales, np.float64).reshape(-1, 1), (n, 3))  # isotropic
    return splat.as_gaussians(means, quats, scales, opac, colors)


def _pad4(g: Gaussians) -> Gaussians:
    """Pads a hand-made scene to 4 Gaussians with culled ones (opacity 0), so hand tests share one compile."""
    n = g.means.shape[0]
    k = 4 - n
    pad = lambda x, v: jnp.concatenate([x, jnp.full((k,) + x.shape[1:], v, x.dtype)])  # noqa: E731
    return Gaussians(pad(g.means, 1.0), pad(g.quats, 0.5), pad(g.scales, 0.01), pad(g.opacities, 0.0),
                     pad(g.colors, 0.0))


def _random_scene(seed: int, n: int, scale=(0.006, 0.03), opac=(0.3, 0.95)) -> Gaussians:
    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.22, 0.22, (n, 3)) + np.array([0.0, 0.0, 0.08])
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    scales = np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1]), (n, 3)))
    return splat.as_gaussians(means, q, scales, rng.uniform(*opac, n), rng.uniform(0, 1, (n, 3)))


def _x64():
    """Float64 enabled locally (``jax.experimental.enable_x64`` where it exists, else ``jax.enable_x64``)."""
    try:
        from jax.experimental import enable_x64

        return enable_x64()
    except ImportError:
        return jax.enable_x64(True)


def _rel(a, b) -> float:
    return float(jnp.linalg.norm(a - b) / (jnp.linalg.norm(b) + 1e-30))


H4 = W4 = 32
BG = (0.1, 0.2, 0.3)
AXIS_RIG = _axis_rig(H4, W4)


HAND_CAP = 4


def _make_vg(rig, h, w, backend, cap, weights, **kw):
    """jit(value_and_grad) of a weighted sum of rgb, depth and alpha; the SplatOutput comes back as aux."""
    wr, wd, wa = (jnp.asarray(x, jnp.float32) for x in weights)

    def loss(g):
        o = splat.render(g, rig, h, w, BG, backend=backend, tile_capacity=cap, **kw)
        return jnp.sum(o.rgb * wr) + jnp.sum(o.depth * wd) + jnp.sum(o.alpha * wa), o

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def _weights(shape, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.5, 1.5, shape + (3,)), rng.uniform(0.5, 1.5, shape), rng.uniform(0.5, 1.5, shape)


HAND_VG = {b: _make_vg(AXIS_RIG, H4, W4, b, HAND_CAP, _weights((1, H4, W4), 0)) for b in ("tiled", "dense")}


def _render4(g, backend="tiled", with_grads=False):
    """Renders a hand-made scene (padded to 4 Gaussians) through the shared compiled function."""
    (_, out), grads = HAND_VG[backend](_pad4(g))
    return (out, grads) if with_grads else out


def _at_pixel(i: int, j: int, z: float, f: float = 40.0) -> list[float]:
    """World (= camera) point that projects onto the centre of pixel (row i, col j) at depth z."""
    return [(j + 0.5 - W4 / 2) * z / f, (i + 0.5 - H4 / 2) * z / f, z]


def _conic(mean, s, f=40.0):
    """Hand-computed conic of an isotropic Gaussian (camera = world frame), eps2d = 0.3."""
    x, y, z = mean
    J = np.array([[f / z, 0, -f * x / z**2], [0, f / z, -f * y / z**2]])
    cov = s**2 * J @ J.T + 0.3 * np.eye(2)
    return np.linalg.inv(cov)


# ---------------------------------------------------------------------------------------- hand-computed


@pytest.mark.parametrize("backend", ["tiled", "dense"])
def test_single_isotropic_gaussian_value_and_falloff(backend):
    mean, s, o, c = _at_pixel(10, 12, 2.0), 0.05, 0.8, np.array([0.9, 0.5, 0.2])
    out = _render4(_gaussians([mean], s, [o], [c]), backend)
    rgb = np.asarray(out.rgb[0])
    Q = _conic(mean, s)
    bg = np.asarray(BG)
    for di, dj in [(0, 0), (0, 1), (1, 0), (1, 1), (-2, 1), (0, 3), (3, -2)]:
        d = np.array([dj, di], np.float64)  # pixel centre minus mean, (x, y)
        power = 0.5 * d @ Q @ d
        a = min(0.99, o * np.exp(-power))
        a = a if a >= 1 / 255 else 0.0
        np.testing.assert_allclose(rgb[10 + di, 12 + dj], a * c + (1 - a) * bg, atol=2e-5)
        np.testing.assert_allclose(float(out.alpha[0, 10 + di, 12 + dj]), a, atol=2e-5)
        np.testing.assert_allclose(float(out.depth[0, 10 + di, 12 + dj]), a * 2.0, atol=5e-5)
    assert float(out.alpha[0, 10, 12]) == pytest.approx(o, abs=1e-6)
    # Far away the pair is skipped (alpha < 1/255): exactly the background.
    np.testing.assert_allclose(rgb[25, 28], bg, atol=1e-7)
    assert float(out.alpha[0, 25, 28]) == 0.0


@pytest.mark.parametrize("backend", ["tiled", "dense"])
def test_two_gaussians_composite_in_depth_order(backend):
    red, green = [1.0, 0, 0], [0, 1.0, 0]
    near, far = _at_pixel(16, 16, 1.5), _at_pixel(16, 16, 3.0)
    bg = np.asarray(BG)
    # Listed far first: the renderer must sort by depth.
    out = _render4(_gaussians([far, near], [0.2, 0.1], [0.5, 0.6], [green, red]), backend)
    exp = 0.6 * np.array(red) + 0.4 * 0.5 * np.array(green) + 0.4 * 0.5 * bg
    np.testing.assert_allclose(np.asarray(out.rgb[0, 16, 16]), exp, atol=2e-5)
    np.testing.assert_allclose(float(out.depth[0, 16, 16]), 0.6 * 1.5 + 0.4 * 0.5 * 3.0, atol=5e-5)
    np.testing.assert_allclose(float(out.alpha[0, 16, 16]), 1 - 0.4 * 0.5, atol=2e-6)
    # Swap the depths: green in front now.
    near2, far2 = _at_pixel(16, 16, 3.0), _at_pixel(16, 16, 1.5)
    out = _render4(_gaussians([far2, near2], [0.2, 0.1], [0.5, 0.6], [green, red]), backend)
    exp = 0.5 * np.array(green) + 0.5 * 0.6 * np.array(red) + 0.5 * 0.4 * bg
    np.testing.assert_allclose(np.asarray(out.rgb[0, 16, 16]), exp, atol=2e-5)


@pytest.mark.parametrize("backend", ["tiled", "dense"])
def test_gaussians_behind_camera_or_before_near_plane_are_culled(backend):
    pts = [[0.0, 0.0, -1.0], [0.01, 0.0, 0.005], [0.0, 0.01, 0.0]]  # behind, inside near plane, on the plane
    g = _gaussians(pts, 0.05, [0.9, 0.9, 0.9], np.ones((3, 3)))
    out = _render4(g, backend)
    np.testing.assert_allclose(np.asarray(out.rgb), np.broadcast_to(BG, out.rgb.shape), atol=1e-7)
    assert float(jnp.max(out.alpha)) == 0.0
    _, grads = _render4(g, backend, with_grads=True)
    for name in FIELDS:
        assert np.all(np.isfinite(np.asarray(getattr(grads, name)))), name


def test_gaussian_straddling_tile_corner_matches_dense():
    # Mean exactly on the corner shared by the 4 tiles of a 32x32 image (pixel coordinates (16, 16)).
    z = 2.0
    mean = [(16.0 - W4 / 2) * z / 40.0, (16.0 - H4 / 2) * z / 40.0, z]
    g = _gaussians([mean, _at_pixel(15, 17, 2.5)], [0.08, 0.05], [0.9, 0.7], [[0.2, 0.4, 0.9], [0.8, 0.1, 0.1]])
    t, d = _render4(g, "tiled"), _render4(g, "dense")
    assert int(t.num_intersections[0]) == 8 and int(t.max_tile_count[0]) == 2
    for k in ("rgb", "alpha", "depth"):
        np.testing.assert_allclose(np.asarray(getattr(t, k)), np.asarray(getattr(d, k)), atol=1e-6)
    assert float(t.alpha[0, 15, 15]) > 0.5 and float(t.alpha[0, 16, 16]) > 0.5


def test_overflow_flag_flips_and_drops_the_farthest():
    pts = [_at_pixel(8, 8, z) for z in (1.0, 1.2, 1.4, 1.6)]
    g = _gaussians(pts, 0.02, [0.3, 0.3, 0.3, 0.3], np.eye(4)[:, :3] + 0.1)  # all four in tile (0, 0) only
    full = _render4(g)
    assert int(full.overflow[0]) == 0 and int(full.max_tile_count[0]) == 4 == HAND_CAP
    # Buffer of 3 slots drops depth rank 3; the tile keeps its 2 nearest of the 3 left: 1 + 1 dropped.
    cut = splat.render(g, AXIS_RIG, H4, W4, BG, backend="tiled", tile_capacity=2, max_intersections=3)
    assert int(cut.overflow[0]) == 2 and int(cut.max_tile_count[0]) == 3 and int(cut.num_intersections[0]) == 4
    near2 = Gaussians(g.means, g.quats, g.scales, g.opacities.at[2:].set(0.0), g.colors)
    np.testing.assert_allclose(np.asarray(cut.rgb), np.asarray(_render4(near2, "dense").rgb), atol=1e-6)
    assert float(jnp.max(jnp.abs(cut.rgb - full.rgb))) > 1e-2


# ------------------------------------------------------------------------------------- tiled vs dense

# N = 2000 Gaussians, 2 views of 48x56 (partial tiles along x), tile capacity 1536.
RN, RH, RW, RV, RCAP = 2000, 48, 56, 2, 1536


@pytest.fixture(scope="module")
def random_vg():
    rig = ring_rig(RV, RH, RW, radius=0.9)
    return {b: _make_vg(rig, RH, RW, b, RCAP, _weights((RV, RH, RW), 1)) for b in ("tiled", "dense")}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tiled_matches_dense_on_random_scenes(random_vg, seed):
    g = _random_scene(seed, RN)
    (_, ot), gt = random_vg["tiled"](g)
    (_, od), gd = random_vg["dense"](g)
    coverage = float(jnp.mean(od.alpha > 0.5))
    assert coverage >= 0.5, coverage
    assert int(jnp.max(ot.max_tile_count)) > RCAP // 2, (ot.max_tile_count, RCAP)
    assert int(jnp.sum(ot.overflow)) == 0
    for k in ("rgb", "alpha", "depth"):
        err = float(jnp.max(jnp.abs(getattr(ot, k) - getattr(od, k))))
        assert err < 1e-4, (k, err)
    for f in FIELDS:
        rel = _rel(getattr(gt, f), getattr(gd, f))
        assert rel < 1e-3, (f, rel)
        assert float(jnp.linalg.norm(getattr(gd, f))) > 0, f


def test_dense_gradients_match_finite_differences_float64():
    with _x64():
        rng = np.random.default_rng(3)
        n = 6
        q = rng.normal(size=(n, 4))
        g = Gaussians(
            means=jnp.asarray(rng.uniform(-0.25, 0.25, (n, 3)) + [0, 0, 2.0], jnp.float64),
            quats=jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), jnp.float64),
            scales=jnp.asarray(rng.uniform(0.05, 0.15, (n, 3)), jnp.float64),
            opacities=jnp.asarray(rng.uniform(0.3, 0.9, n), jnp.float64),
            colors=jnp.asarray(rng.uniform(0, 1, (n, 3)), jnp.float64),
        )
        K = jnp.asarray([[[20.0, 0, 8.0], [0, 20.0, 8.0], [0, 0, 1]]], jnp.float64)
        rig = Rig(K=K, cam2world=jnp.eye(4, dtype=jnp.float64)[None])
        wimg = jnp.asarray(rng.uniform(size=(1, 16, 16, 3)), jnp.float64)

        def loss(gg):
            o = splat.render(gg, rig, 16, 16, BG, backend="dense")
            return jnp.sum(o.rgb * wimg) + jnp.sum(o.depth * wimg[..., 0]) + jnp.sum(o.alpha * wimg[..., 1])

        vg = jax.jit(jax.value_and_grad(loss))
        value, grads = vg(g)
        assert value.dtype == jnp.float64 and grads.means.dtype == jnp.float64
        h = 1e-6
        for f in FIELDS:
            for trial in range(1):
                d = jnp.asarray(rng.normal(size=getattr(g, f).shape), jnp.float64)
                fp = vg(g.replace(**{f: getattr(g, f) + h * d}))[0]
                fm = vg(g.replace(**{f: getattr(g, f) - h * d}))[0]
                fd = float((fp - fm) / (2 * h))
                an = float(jnp.sum(getattr(grads, f) * d))
                assert abs(fd - an) <= 1e-6 * max(1.0, abs(fd)), (f, trial, fd, an)


# ----------------------------------------------------------------------------------------- batching

BN, BHW, BV, BCAP = 300, 32, 2, 256


@pytest.fixture(scope="module")
def batch():
    scenes = [_random_scene(10 + i, BN, scale=(0.01, 0.04)) for i in range(3)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    rigs = [ring_rig(BV, BHW, BHW, azimuth_offset_deg=15.0 * i) for i in range(3)]
    stacked_rig = Rig(K=jnp.stack([r.K for r in rigs]), cam2world=jnp.stack([r.cam2world for r in rigs]))
    traces = []

    def loss(g, rig, backend, interpret):
        traces.append(backend)
        o = splat.render(g, rig, BHW, BHW, BG, backend=backend, tile_capacity=BCAP, interpret=interpret)
        return jnp.sum(o.rgb * wr) + jnp.sum(o.depth) + jnp.sum(o.alpha * wa), o

    wr, _, wa = _weights((BV, BHW, BHW), 2)
    vg = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=(2, 3))
    return dict(scenes=scenes, stacked=stacked, rigs=rigs, stacked_rig=stacked_rig, vg=vg, traces=traces)


def _render_b(g, rig, backend="tiled", interpret=False):
    return splat.render(g, rig, BHW, BHW, BG, backend=backend, tile_capacity=BCAP, interpret=interpret)


def test_vmap_and_native_batch_equal_python_loop(batch):
    loop = [batch["vg"](g, r, "tiled", False)[0][1] for g, r in zip(batch["scenes"], batch["rigs"])]
    vm = jax.jit(jax.vmap(_render_b))(batch["stacked"], batch["stacked_rig"])
    native = _render_b(batch["stacked"], batch["stacked_rig"])
    assert native.rgb.shape == (3, BV, BHW, BHW, 3) and native.overflow.shape == (3, BV)
    for i, ref in enumerate(loop):
        for k in ("rgb", "alpha", "depth", "overflow", "max_tile_count", "num_intersections"):
            np.testing.assert_allclose(np.asarray(getattr(vm, k)[i]), np.asarray(getattr(ref, k)), atol=1e-5)
            np.testing.assert_allclose(np.asarray(getattr(native, k)[i]), np.asarray(getattr(ref, k)), atol=1e-5)
    assert float(jnp.mean(native.alpha > 0.5)) > 0.3
    ni, mt = splat.count_intersections(batch["scenes"][0], batch["rigs"][0], BHW, BHW)
    np.testing.assert_array_equal(np.asarray(ni), np.asarray(loop[0].num_intersections))
    np.testing.assert_array_equal(np.asarray(mt), np.asarray(loop[0].max_tile_count))


def test_no_recompilation_for_same_shapes(batch):
    vg, traces = batch["vg"], batch["traces"]
    vg(batch["scenes"][0], batch["rigs"][0], "tiled", False)
    outer = len(traces)
    # the renderer's own jitted core, called eagerly: one cache entry per static configuration
    one = lambda g, r: splat.render(g, r, BHW, BHW, BG, backend="tiled", tile_capacity=BCAP)  # noqa: E731
    jax.block_until_ready(one(batch["scenes"][0], batch["rigs"][0]))
    inner = api._render_batch._cache_size()
    for g, r in zip(batch["scenes"], batch["rigs"]):  # new Gaussians, new cameras, same shapes
        jax.block_until_ready(vg(g, r, "tiled", False))
        jax.block_until_ready(one(g, r))
    assert len(traces) == outer and api._render_batch._cache_size() == inner


# ----------------------------------------------------------------------------------------- colour models


def test_sh_degree_zero_and_one():
    f_dc = np.array([[0.7, -0.4, 0.2], [-3.0, 0.1, 0.0]])
    dirs = jnp.asarray([[[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]])  # (V=1, N=2, 3)
    sh0 = sh_to_rgb(jnp.asarray(f_dc[:, None, :]), dirs)
    np.testing.assert_allclose(np.asarray(sh0[0]), np.maximum(SH_C0 * f_dc + 0.5, 0.0), atol=1e-6)
    c1 = np.zeros((2, 4, 3))
    c1[:, 0] = f_dc
    c1[:, 3] = 0.5  # the x coefficient: SH_C1 * (-x) * 0.5
    sh1 = np.asarray(sh_to_rgb(jnp.asarray(c1), dirs)[0])
    np.testing.assert_allclose(sh1[0], np.maximum(SH_C0 * f_dc[0] + 0.5, 0), atol=1e-6)
    np.testing.assert_allclose(sh1[1], np.maximum(SH_C0 * f_dc[1] + 0.5 - SH_C1 * 0.6 * 0.5, 0), atol=1e-6)
    # Through render: degree-1 coefficients with zero higher bands give the plain-RGB image.
    mean = _at_pixel(12, 20, 2.0)
    a = _render4(_gaussians([mean], 0.06, [0.8], SH_C0 * f_dc[:1] + 0.5))
    g = _pad4(_gaussians([mean], 0.06, [0.8], np.zeros((1, 3))))
    cols = np.zeros((4, 4, 3), np.float32)
    cols[0, 0] = f_dc[0]
    b = splat.render(g.replace(colors=jnp.asarray(cols)), AXIS_RIG, H4, W4, BG, backend="dense")
    np.testing.assert_allclose(np.asarray(a.rgb), np.asarray(b.rgb), atol=1e-6)


# ------------------------------------------------------------------------------------ Pallas kernel

needs_pallas = pytest.mark.skipif(pallas_gpu.import_error() is not None,
                                  reason=f"Pallas Triton unavailable: {pallas_gpu.import_error()}")


@needs_pallas
def test_pallas_kernel_interpret_matches_tiled(batch):
    g, rig = batch["scenes"][0], batch["rigs"][0]
    (_, ok), gk = batch["vg"](g, rig, "pallas", True)
    (_, ox), gx = batch["vg"](g, rig, "tiled", False)
    for k in ("rgb", "alpha", "depth"):
        assert float(jnp.max(jnp.abs(getattr(ok, k) - getattr(ox, k)))) < 1e-5, k
    for f in FIELDS:
        assert _rel(getattr(gk, f), getattr(gx, f)) < 1e-5, f


@needs_pallas
def test_pallas_grouped_backward_interpret_matches_tiled(batch):
    """The kernel-v2 experiment: the backward writing per-warp partial sums (bwd_groups = 8, each group one warp's
    32 pixels) gives the gradients of the XLA path (the forward is the same kernel)."""
    g, rig = batch["scenes"][0], batch["rigs"][0]
    wr, _, wa = _weights((BV, BHW, BHW), 2)

    def loss(g, groups):
        o = splat.render(g, rig, BHW, BHW, BG, backend="pallas", tile_capacity=BCAP, interpret=True,
                         bwd_groups=groups)
        return jnp.sum(o.rgb * wr) + jnp.sum(o.depth) + jnp.sum(o.alpha * wa)

    gk = jax.jit(jax.grad(loss), static_argnums=1)(g, 8)
    (_, _), gx = batch["vg"](g, rig, "tiled", False)
    for f in FIELDS:
        assert _rel(getattr(gk, f), getattr(gx, f)) < 1e-5, f
    assert float(jnp.max(jnp.abs(gk.means))) > 0.0
    with pytest.raises(ValueError, match="bwd_groups"):
        splat.render(g, rig, BHW, BHW, BG, backend="tiled", bwd_groups=3)


@needs_pallas
def test_pallas_kernels_lower_to_triton_for_cuda(batch):
    """Lowers forward + backward for the CUDA platform on this CPU machine (Triton IR generation; the PTX
    compile happens only on a GPU)."""
    g, rig = batch["scenes"][0], batch["rigs"][0]
    opts = dict(tile_capacity=BCAP, max_intersections=None, near_plane=0.01, far_plane=1e10, eps2d=0.3,
                radius_clip=0.0, tile_size=16, chunk=4, num_warps=8, interpret=False)

    def loss(g):
        return jnp.sum(api.render_resolved(g, rig, BHW, BHW, BG, backend="pallas", **opts).rgb)

    def loss_grouped(g):  # the kernel-v2 experiment's backward (per-warp partial sums)
        return jnp.sum(api.render_resolved(g, rig, BHW, BHW, BG, backend="pallas", **opts, bwd_groups=8).rgb)

    try:
        lowered = jax.jit(jax.grad(loss)).trace(g).lower(lowering_platforms=("cuda",))
        grouped = jax.jit(jax.grad(loss_grouped)).trace(g).lower(lowering_platforms=("cuda",))
        # jax.vmap over scenes: pallas_call's batching rule adds a grid axis.
        vmapped = jax.jit(jax.vmap(jax.grad(loss))).trace(batch["stacked"]).lower(lowering_platforms=("cuda",))
    except Exception as e:  # a jaxlib without the CUDA lowering rules
        if "cuda" in str(e).lower() and "platform" in str(e).lower():
            pytest.skip(f"cannot lower for CUDA here: {e}")
        raise
    assert lowered.as_text().count("xla.gpu.triton") == 2
    assert grouped.as_text().count("xla.gpu.triton") == 2
    assert vmapped.as_text().count("xla.gpu.triton") == 2


def test_backend_resolution_on_cpu():
    assert splat.resolve_backend("auto") == ("pallas" if jax.default_backend() == "gpu" and
                                             api.probe_pallas() is None else "tiled")
    assert splat.resolve_backend("dense") == "dense"
    if jax.default_backend() != "gpu":
        with pytest.warns(RuntimeWarning, match="tiled XLA path"):
            assert splat.resolve_backend("pallas") == "tiled"
    with pytest.raises(ValueError, match="unknown splat backend"):
        splat.resolve_backend("cuda")


# ------------------------------------------------------------------------------------------ bad input


def test_bad_input_raises_value_error():
    g = _pad4(_gaussians([_at_pixel(3, 3, 2.0)], 0.05, [0.5], [[1, 0, 0]]))
    with pytest.raises(ValueError, match="quats"):
        splat.render(g.replace(quats=g.quats[:, :3]), AXIS_RIG, H4, W4)
    with pytest.raises(ValueError, match="colors"):
        splat.render(g.replace(colors=jnp.zeros((4, 2, 3))), AXIS_RIG, H4, W4)
    with pytest.raises(ValueError, match="height"):
        splat.render(g, AXIS_RIG, 0, W4)
    with pytest.raises(ValueError, match="backend"):
        splat.render(g, AXIS_RIG, H4, W4, backend="optix")
    with pytest.raises(ValueError, match="chunk"):
        splat.render(g, AXIS_RIG, H4, W4, chunk=24)
    with pytest.raises(ValueError, match="background"):
        splat.render(g, AXIS_RIG, H4, W4, background=(1.0, 0.0))
    with pytest.raises(ValueError, match="32"):
        big_rig = Rig(K=jnp.repeat(AXIS_RIG.K, 64, 0), cam2world=jnp.repeat(AXIS_RIG.cam2world, 64, 0))
        gbig = jax.tree_util.tree_map(lambda x: jnp.zeros((2**17,) + x.shape[1:], x.dtype), g)
        splat.render(gbig, big_rig, 1024, 1024, backend="tiled")
