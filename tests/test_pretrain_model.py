"""GEM3D pretraining model, losses and train steps on tiny synthetic scenes (CPU).

The renderer is a small dense stand-in (isotropic screen-space Gaussians, depth-sorted alpha compositing) passed
as ``render_fn``, so these tests do not depend on the splatting kernel's speed; the real one has the same
signature (``gem3d_jax.splat.render``).
"""

from __future__ import annotations

import dataclasses
import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from envs import cameras
from gem3d_jax import geometry as geo
from gem3d_jax import train_utils
from gem3d_jax.metrics import mean_psnr, ssim
from gem3d_jax.pretrain import (
    GEM3D,
    BaselineConfig,
    GEM3DConfig,
    ManiGaussianBaseline,
    ReconstructorConfig,
    baseline_loss,
    chamfer_loss,
    focal_photometric_loss,
    init_train_state,
    make_train_step,
    mse,
    pick_one_view,
    pretrain_loss,
    render_enabled,
    repeats_at,
    select_views,
    supervision_view_mask,
    validate_batch,
    vmap_render,
)
from experiments.configs import gem3d_model

FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
cjit = functools.partial(jax.jit, compiler_options=FAST)
H = W = 20  # input view
HS = WS = 16  # supervision views
NV = 2


build = train_utils.build_module  # one compiled init instead of one eager compile per parameter shape


def _stand_in_one(g, rig, height, width, background):
    """Dense single-scene test renderer: isotropic screen-space Gaussians (sigma = f * mean scale / z), sorted by
    depth, alpha-composited front to back."""
    w2c = rig.world2cam()
    pc = jnp.einsum("vij,nj->vni", w2c[:, :3, :3], g.means) + w2c[:, None, :3, 3]
    z = pc[..., 2]
    zc = jnp.maximum(z, 1e-3)
    fx, cx, cy = rig.K[:, 0, 0][:, None], rig.K[:, 0, 2][:, None], rig.K[:, 1, 2][:, None]
    u = fx * pc[..., 0] / zc + cx
    v = rig.K[:, 1, 1][:, None] * pc[..., 1] / zc + cy
    sig = fx * jnp.mean(g.scales, -1)[None] / zc + 0.5
    jj, ii = jnp.meshgrid(jnp.arange(width) + 0.5, jnp.arange(height) + 0.5)
    px = jnp.stack([jj.ravel(), ii.ravel()], -1)  # (P, 2)
    order = jnp.argsort(z, axis=-1)
    take = jax.vmap(lambda a, o: a[o])
    u, v, sig, zs = take(u, order), take(v, order), take(sig, order), take(z, order)
    op, col = g.opacities[order], g.colors[order]  # (V, N), (V, N, 3)
    d2 = ((px[None, :, None, 0] - u[:, None]) ** 2 + (px[None, :, None, 1] - v[:, None]) ** 2) / sig[:, None] ** 2
    alpha = jnp.clip(op[:, None] * jnp.exp(-0.5 * d2) * (zs[:, None] > 0.01), 0.0, 0.99)  # (V, P, N)
    trans = jnp.cumprod(1.0 - alpha, axis=-1)
    t_before = jnp.concatenate([jnp.ones_like(trans[..., :1]), trans[..., :-1]], -1)
    rgb = jnp.einsum("vpn,vnc->vpc", t_before * alpha, col) + trans[..., -1:] * background
    return types.SimpleNamespace(rgb=rgb.reshape(-1, height, width, 3))


stand_in_render = vmap_render(_stand_in_one)  # batched, like gem3d_jax.splat.render


def real_render():
    """The project's splatting kernel (tiled XLA path on CPU), or the stand-in where it is not available."""
    try:
        from gem3d_jax.splat import render
    except ImportError:  # pragma: no cover - the renderer lives in another package of this repo
        return stand_in_render
    return functools.partial(render, backend="tiled", tile_capacity=128)


def scene_surface(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on a synthetic tabletop: the table plane z = 0 plus a box whose position depends on the seed."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.12, 0.12, 2)
    top = rng.uniform(-0.25, 0.25, (n, 2))
    z = np.where(np.all(np.abs(top - c) < 0.06, -1), 0.15, 0.0)
    pts = np.concatenate([top, z[:, None]], -1).astype(np.float32)
    rgb = np.where(z[:, None] > 0, [0.9, 0.2, 0.1], [0.4, 0.4, 0.45]).astype(np.float32)
    return pts, rgb


def make_batch(cfg: GEM3DConfig, seeds=(0,), *, empty=()) -> dict:
    """A pretraining batch of synthetic scenes (see gem3d_jax.pretrain.losses for the keys)."""
    out = {k: [] for k in ("rgb", "points", "valid", "sup_rgb", "sup_K", "sup_cam2world", "sup_mask")}
    for i in range(len(cfg.stage_sizes)):
        out[f"gt_points_{i}"], out[f"gt_mask_{i}"] = [], []
    K = cameras.intrinsics(50.0, HS, WS)
    poses = [cameras.look_at((0.6, 0.0, 0.5), (0, 0, 0.05)), cameras.look_at((0.0, 0.6, 0.5), (0, 0, 0.05))]
    for s in seeds:
        pts, rgb = scene_surface(s, H * W)
        dense, _ = scene_surface(s, 2000)
        if s in empty:
            pts = pts + np.float32(5.0)  # the whole view falls outside the bounds
        out["points"].append(pts.reshape(H, W, 3))
        out["rgb"].append(rgb.reshape(H, W, 3))
        out["valid"].append(np.ones((H, W), bool))
        for i, n in enumerate(cfg.stage_sizes):
            idx, ok = geo.fps_numpy(dense, None, n)
            out[f"gt_points_{i}"].append(dense[idx])
            out[f"gt_mask_{i}"].append(ok)
        out["sup_rgb"].append(np.random.default_rng(s).random((NV, HS, WS, 3)).astype(np.float32))
        out["sup_K"].append(np.stack([K] * NV).astype(np.float32))
        out["sup_cam2world"].append(np.stack(poses).astype(np.float32))
        out["sup_mask"].append(np.array([True, True]))
    return {k: jnp.asarray(np.stack(v)) for k, v in out.items()}


@pytest.fixture(scope="module")
def cfg():
    return gem3d_model("test")


@pytest.fixture(scope="module")
def model(cfg):
    return build(lambda: GEM3D(cfg, rngs=nnx.Rngs(0)))


@pytest.fixture(scope="module")
def forward(model):
    g, st = nnx.split(model)
    fn = cjit(lambda s, b: nnx.merge(g, s)(b["rgb"], b["points"], b["valid"]))
    return lambda b: fn(st, b)


# ---------------------------------------------------------------------------------------------------------------
# Configs


def test_config_sizes_and_validation(cfg):
    assert cfg.stage_sizes == (27, 54, 108, 216)
    assert cfg.recon.stage_ids == (0, 1, 2, 3)
    assert cfg.D == 16 and cfg.bounds_array().shape == (2, 3)
    no_sf = dataclasses.replace(cfg.recon, use_snowflake=False)
    assert no_sf.stage_ids == (0, 3)
    paper = ReconstructorConfig()
    assert paper.stage_sizes == (343, 686, 1372, 5488)
    with pytest.raises(ValueError, match="up_factors"):
        ReconstructorConfig(up_factors=(2, 2), disp_scales=(0.1,))
    with pytest.raises(ValueError, match="bounds"):
        dataclasses.replace(cfg.extractor, bounds=(0, 0, 0, -1, 1, 1))
    with pytest.raises(ValueError, match="kind"):
        dataclasses.replace(cfg.extractor.encoder2d, kind="resnet")


# ---------------------------------------------------------------------------------------------------------------
# Forward pass


def test_forward_shapes_and_init(cfg, forward):
    b = make_batch(cfg, seeds=(0, 1))
    out = forward(b)
    assert out["F"].shape == (2, 16, 16, 16, 32)
    assert [p.shape for p in out["points"]] == [(2, n, 3) for n in cfg.stage_sizes]
    g = out["gaussians"]
    assert g.means.shape == (2, 216, 3) and g.quats.shape == (2, 216, 4) and g.colors.shape == (2, 216, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g.quats), axis=-1), 1.0, rtol=1e-5)
    gc = cfg.gaussians
    assert np.all(np.asarray(g.scales) > gc.scale_min) and np.all(np.asarray(g.scales) < gc.scale_max)
    assert abs(float(jnp.mean(g.opacities)) - 0.12) < 0.03  # sigmoid(-2) at init
    np.testing.assert_array_equal(np.asarray(g.means), np.asarray(out["points"][-1]))  # centres = final points
    seeds = np.asarray(out["points"][0])
    lo, hi = cfg.bounds_array()
    assert np.all(seeds >= lo) and np.all(seeds <= hi)
    aux = out["aux"]
    assert aux["points"].shape == (2, 256, 3) and aux["occ"].shape == (2, 16, 16, 16, 10)
    np.testing.assert_array_equal(np.asarray(aux["num_points"]), [400, 400])
    assert int(aux["num_empty"]) == 0
    # SPD displacements are bounded by their per-stage scale.
    for i, (r, s) in enumerate(zip(cfg.recon.up_factors, cfg.recon.disp_scales)):
        par, ch = np.asarray(out["points"][i]), np.asarray(out["points"][i + 1])
        assert np.all(np.abs(ch.reshape(2, -1, r, 3) - par[:, :, None]) <= s + 1e-6)


def test_empty_crop_is_masked_and_counted(cfg, model):
    b = make_batch(cfg, seeds=(0, 1), empty=(1,))
    ext = model.extractor
    g, st = nnx.split(ext)
    run = cjit(lambda s, bb: nnx.merge(g, s)(bb["rgb"], bb["points"], bb["valid"]))
    # NaN points at invalid pixels (a depth miss) never leak into the features.
    nan_b = dict(b, points=b["points"].at[0, :4].set(jnp.nan), valid=b["valid"].at[0, :4].set(False))
    F, aux = run(st, nan_b)
    assert bool(jnp.all(jnp.isfinite(F))) and int(aux["num_points"][0]) == 400 - 4 * W
    F, aux = run(st, b)
    assert bool(jnp.all(jnp.isfinite(F)))
    np.testing.assert_array_equal(np.asarray(aux["ok"]), [True, False])
    assert int(aux["num_empty"]) == 1 and int(aux["num_points"][1]) == 0
    assert float(jnp.abs(F[1]).max()) == 0.0 and float(jnp.abs(F[0]).max()) > 0
    assert not bool(jnp.any(aux["point_mask"][1]))


# ---------------------------------------------------------------------------------------------------------------
# Losses


def test_focal_loss_gamma0_is_mse_and_weights_are_detached():
    rng = np.random.default_rng(0)
    p = jnp.asarray(rng.random((2, 3, 8, 8, 3)), jnp.float32)
    t = jnp.asarray(rng.random((2, 3, 8, 8, 3)), jnp.float32)
    m = jnp.asarray(rng.random((2, 3)) > 0.3)
    f = cjit(focal_photometric_loss, static_argnums=2)
    np.testing.assert_allclose(float(f(p, t, 0.0, None)), float(jnp.mean((p - t) ** 2)), rtol=1e-6)
    ref = float(jnp.sum(((p - t) ** 2) * m[..., None, None, None]) / (m.sum() * 8 * 8 * 3))
    np.testing.assert_allclose(float(f(p, t, 0.0, m)), ref, rtol=1e-5)
    assert float(f(p, t, 2.0, None)) < float(f(p, t, 0.0, None))
    # Detached weights: d/dp sum(w e^2)/n = 2 w e / n with w held constant.
    e = p - t
    w = (jnp.abs(e) / jnp.max(jnp.abs(e), axis=(-3, -2, -1), keepdims=True)) ** 1.0
    grad = cjit(jax.grad(lambda x: focal_photometric_loss(x, t, 1.0)))(p)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(2 * w * e / e.size), rtol=1e-4, atol=1e-9)
    with pytest.raises(ValueError):
        focal_photometric_loss(p, t, -1.0)


def test_chamfer_loss_zero_for_identical_clouds_and_metrics():
    rng = np.random.default_rng(0)
    sets = [jnp.asarray(rng.standard_normal((2, n, 3)), jnp.float32) for n in (5, 9)]
    masks = [jnp.ones((2, n), bool) for n in (5, 9)]
    fn = cjit(lambda a, b, m: chamfer_loss(a, b, m))
    total, per = fn(sets, sets, masks)
    assert float(total) == 0.0 and per.shape == (2,)
    shifted = [s + jnp.array([0.1, 0.0, 0.0]) for s in sets]
    total, per = fn(shifted, sets, masks)
    # Every point's nearest neighbour is its own copy shifted by 0.1 m (clouds spread >> 0.1): 2 directions x 0.01.
    np.testing.assert_allclose(np.asarray(per), 0.02, rtol=1e-3)
    a = jnp.asarray(rng.random((3, 16, 16, 3)), jnp.float32)
    np.testing.assert_allclose(np.asarray(cjit(ssim)(a, a)), 1.0, rtol=1e-5)
    b = jnp.clip(a + 0.1, 0, 1)
    np.testing.assert_allclose(float(cjit(mean_psnr)(a, a + 0.1)), 20.0, rtol=1e-4)  # MSE 0.01 -> 20 dB
    assert float(cjit(mse)(a, b)) > 0


def test_view_selection_helpers():
    avail = jnp.array([[True] * 8, [True, False, True, False, True, False, False, False]])
    m = supervision_view_mask(avail, 4)
    np.testing.assert_array_equal(np.asarray(m.sum(-1)), [4, 3])
    np.testing.assert_array_equal(np.asarray(m[0]), [True] * 4 + [False] * 4)
    mr = supervision_view_mask(avail, 2, jax.random.key(0))
    assert np.all(np.asarray(mr.sum(-1)) == 2) and not np.any(np.asarray(mr & ~avail))
    assert int(supervision_view_mask(avail, 0).sum()) == 0
    batch = dict(sup_rgb=jnp.arange(2 * 8, dtype=jnp.float32).reshape(2, 8, 1, 1, 1) * jnp.ones((1, 1, 2, 2, 3)),
                 sup_K=jnp.zeros((2, 8, 3, 3)), sup_cam2world=jnp.zeros((2, 8, 4, 4)), sup_mask=avail)
    sel = select_views(batch, 2)
    assert sel["sup_rgb"].shape == (2, 2, 2, 2, 3) and sel["sup_mask"].shape == (2, 2)
    np.testing.assert_array_equal(np.asarray(sel["sup_rgb"][:, :, 0, 0, 0]), [[0, 1], [8, 10]])
    assert repeats_at(0, 100) == 4 and repeats_at(26, 100) == 3 and repeats_at(99, 100) == 1
    assert not render_enabled(39_999, 40_000) and render_enabled(40_000, 40_000)


def test_validate_batch_names_bad_keys(cfg):
    b = make_batch(cfg)
    validate_batch(b, cfg, use_render=True)
    bad = dict(b)
    bad["gt_points_2"] = b["gt_points_2"][:, :10]
    with pytest.raises(ValueError, match="gt_points_2"):
        validate_batch(bad, cfg, use_render=False)
    bad = {k: v for k, v in b.items() if k != "sup_K"}
    validate_batch(bad, cfg, use_render=False)
    with pytest.raises(KeyError, match="sup_K"):
        validate_batch(bad, cfg, use_render=True)
    bad = dict(b, points=b["points"].at[0, 0, 0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match="NaN"):
        validate_batch(bad, cfg, use_render=False)


# ---------------------------------------------------------------------------------------------------------------
# Train steps


class _Counter:
    def __init__(self):
        self.n = 0

    def loss(self, model, batch, **kw):
        self.n += 1  # runs at trace time only
        return pretrain_loss(model, batch, **kw)


@pytest.fixture(scope="module")
def steps(cfg, model):
    """Both phases' jitted steps (each compiled once for the whole module), the optimizer, the trace counters."""
    # flatten: one fused update (far less to compile on CPU). No weight decay, so that a parameter without
    # gradient stays exactly where it is (AdamW's decoupled decay would shrink it).
    opt = optax.flatten(optax.adamw(3e-3, weight_decay=0.0))
    graphdef, state = init_train_state(model, opt)
    counters = {True: _Counter(), False: _Counter()}
    fns = {r: make_train_step(graphdef, opt, cfg, real_render(), r, loss_fn=counters[r].loss,
                              compiler_options=FAST) for r in (True, False)}
    return dict(fns=fns, counters=counters, state=state, opt=opt, graphdef=graphdef)


def _fresh(state):
    return jax.tree.map(jnp.copy, state)  # steps donate their input state


def test_each_phase_compiles_once_and_render_off_has_no_render_gradient(cfg, steps):
    key = jax.random.key(0)
    b0, b1 = make_batch(cfg, seeds=(0,)), make_batch(cfg, seeds=(1,))
    for use_render in (False, True):
        fn, counter = steps["fns"][use_render], steps["counters"][use_render]
        st = _fresh(steps["state"])
        st1, m1 = fn(st, b0, key)
        p1 = jax.tree.map(jnp.copy, st1.params)  # st1 is donated to the next call
        st2, m2 = fn(st1, b1, key)
        assert counter.n == 1, f"use_render={use_render}: traced {counter.n} times"
        assert int(st2.step) == 2
        for m in (m1, m2):
            assert all(bool(jnp.isfinite(v)) for v in m.values()), m
        assert ("psnr" in m1) == use_render and ("ssim" in m1) == use_render
        # Which parameters moved: the Gaussian head only when rendering (no gradient reaches it otherwise).
        p0 = steps["state"].params
        moved = jax.tree.map(lambda a, c: float(jnp.abs(a - c).max()), p0["gaussian_head"], p1["gaussian_head"])
        head_moved = max(jax.tree.leaves(moved))
        if use_render:
            assert head_moved > 0 and float(m1["rend"]) > 0
        else:
            assert head_moved == 0.0
        ext_moved = jax.tree.map(lambda a, c: float(jnp.abs(a - c).max()), p0["extractor"], p1["extractor"])
        assert max(jax.tree.leaves(ext_moved)) > 0


def test_overfit_one_scene_reduces_chamfer(cfg, steps):
    fn = steps["fns"][False]
    st = _fresh(steps["state"])
    b = make_batch(cfg, seeds=(3,))
    key = jax.random.key(1)
    first = None
    for i in range(40):
        st, m = fn(st, b, key)
        if first is None:
            first = float(m["rec"])
    last = float(m["rec"])
    assert last < 0.6 * first, (first, last)


# ---------------------------------------------------------------------------------------------------------------
# Ablation switches and the baseline


def test_ablation_variants_forward_and_loss(cfg):
    abl = cfg.replace(recon=dataclasses.replace(cfg.recon, use_dca=False, use_snowflake=False, nodca_pool=4),
                      loss=dataclasses.replace(cfg.loss, focal_gamma=0.0))
    m = build(lambda: GEM3D(abl, rngs=nnx.Rngs(1)))
    g, p, rest = nnx.split(m, nnx.Param, ...)
    b = make_batch(abl, seeds=(0,))

    @cjit
    def run(p, b):
        def f(q):
            return pretrain_loss(nnx.merge(g, q, rest), b, render_fn=stand_in_render, cfg=abl, use_render=True)

        (loss, met), grads = jax.value_and_grad(f, has_aux=True)(p)
        out = nnx.merge(g, p, rest)(b["rgb"], b["points"], b["valid"], with_gaussians=False)
        return loss, met, grads, out["points"]

    loss, met, grads, pts = run(p, b)
    assert [x.shape for x in pts] == [(1, 27, 3), (1, 216, 3)]  # seeds + the single-step output
    assert set(k for k in met if k.startswith("cd_") and k != "cd_final") == {"cd_0", "cd_3"}
    assert bool(jnp.isfinite(loss)) and float(met["rend"]) > 0
    np.testing.assert_allclose(float(met["rend"]), float(met["mse"]), rtol=1e-5)  # gamma 0 -> plain MSE
    assert m.seeds.dca is None and m.decoder.stages is None
    assert float(jnp.abs(grads["decoder"]["single"]["layers"][0]["kernel"][...]).sum()) > 0
    assert float(jnp.abs(grads["seeds"]["plain"]["attn"]["to_kv"]["kernel"][...]).sum()) > 0


def test_baseline_one_view_mse_and_chamfer(cfg):
    bcfg = BaselineConfig.from_gem3d(cfg)
    m = build(lambda: ManiGaussianBaseline(bcfg, rngs=nnx.Rngs(2)))
    g, p, rest = nnx.split(m, nnx.Param, ...)
    b = make_batch(cfg, seeds=(0, 1))
    b["sup_mask"] = jnp.array([[False, True], [True, True]])

    @cjit
    def run(p, b, key):
        def f(q):
            return baseline_loss(nnx.merge(g, q, rest), b, render_fn=stand_in_render, cfg=bcfg, key=key)

        (loss, met), grads = jax.value_and_grad(f, has_aux=True)(p)
        out = nnx.merge(g, p, rest)(b["rgb"], b["points"], b["valid"])
        return loss, met, grads, out

    loss, met, grads, out = run(p, b, jax.random.key(0))
    assert out["gaussians"].means.shape == (2, 256, 3) and out["points"].shape == (2, 256, 3)
    assert bool(jnp.isfinite(loss)) and float(loss) > 0 and float(met["cd"]) > 0
    scales = np.asarray(out["gaussians"].scales)
    assert np.all(scales <= 0.05 + 1e-7) and np.all(scales > 0)
    assert float(jnp.abs(grads["gaussian_head"]["net"]["lin_out"]["kernel"][...]).sum()) > 0
    assert float(jnp.abs(grads["extractor"]["unet"]["head"]["kernel"][...]).sum()) > 0
    # One random available view per scene: scene 0 can only get view 1.
    picks = np.stack([np.asarray(pick_one_view(b["sup_mask"], jax.random.key(i))) for i in range(8)])
    assert np.all(picks[:, 0] == 1) and set(picks[:, 1]) <= {0, 1}
    with pytest.raises(ValueError):
        baseline_loss(m, b, render_fn=stand_in_render, cfg=bcfg, use_render=False, key=jax.random.key(0))


def test_merge_partial_input_keeps_far_observed_points_and_tokens():
    """SnowflakeNet's seed merge: S seeds out; an observed point far from every generated seed is kept and carries
    its nearest generated seed's token; a fully masked observation leaves the generated seed set unchanged."""
    from gem3d_jax.pretrain.model import merge_partial_input

    S, N, Q = 8, 16, 4
    rng = np.random.default_rng(0)
    seeds = jnp.asarray(rng.uniform(-0.1, 0.1, (1, S, 3)), jnp.float32)
    tokens = jnp.asarray(rng.normal(size=(1, S, Q)), jnp.float32)
    obs = jnp.asarray(rng.uniform(-0.1, 0.1, (1, N, 3)), jnp.float32).at[0, 3].set(jnp.array([1.0, 1.0, 1.0]))
    mask = jnp.ones((1, N), bool)
    s2, t2 = merge_partial_input(seeds, tokens, obs, mask)
    assert s2.shape == (1, S, 3) and t2.shape == (1, S, Q)
    far = np.where(np.all(np.isclose(np.asarray(s2[0]), 1.0), -1))[0]
    assert len(far) == 1, "the far observed point is one of the seeds"
    nearest = int(np.argmin(np.sum((np.asarray(seeds[0]) - 1.0) ** 2, -1)))
    np.testing.assert_allclose(np.asarray(t2[0, far[0]]), np.asarray(tokens[0, nearest]))
    s3, t3 = merge_partial_input(seeds, tokens, obs, jnp.zeros((1, N), bool))
    assert sorted(map(tuple, np.asarray(s3[0]).round(6))) == sorted(map(tuple, np.asarray(seeds[0]).round(6)))
    g = jax.grad(lambda s: jnp.sum(merge_partial_input(s, tokens, obs, mask)[0] ** 2))(seeds)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0
