"""Tests of the joint 3D baselines (issue 18): GNFactor's NeRF branch and ManiGaussian's Gaussian branch, trained
with the PerAct policy (gem3d_jax/policy/aux_gnfactor.py, aux_manigaussian.py).

Tiny shapes on CPU: the unit-test policy (D = 16), a 16 x 16 front view, 2 surround views of 16 x 16. The
supervision images are renders of a fixed "ground-truth" Gaussian scene (a coloured plane plus a block) through two
of the surround8 cameras; o_{t+1}'s are the same scene with the block moved.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from envs import cameras
from experiments.configs import policy_model
from gem3d_jax import geometry as geo
from gem3d_jax.policy import language, train_step as ts_mod
from gem3d_jax.policy.aux_gnfactor import fine_samples, pixel_rays, stratified_samples, volume_render
from gem3d_jax.policy.aux_manigaussian import GaussianRegressor
from gem3d_jax.policy.model import PolicyModel
from gem3d_jax.splat import Gaussians, render, render_dense

H = W = 16
HS = WS = 16
B = 2
VIEWS = (0, 3)  # two of the 8 ring cameras
STEPS = 15
FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}  # gem3d_jax.train_utils
SENTENCES = ["take the steak off the grill", "turn left tap"]
AUX_SIZES = dict(aux_hidden=32, aux_blocks=2, aux_combine_layer=2, nerf_rays=96, nerf_coarse=16, nerf_fine=8,
                 nerf_fine_depth=4, nerf_near=0.4, nerf_far=1.8, mg_dyna_warmup_frac=0.0, aux_splat_backend="tiled",
                 aux_tile_capacity=256)


def _scene(shift: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) points (a plane at z = 0, its middle rows a block raised to z = 0.1 and moved by ``shift`` in x) and
    their colours (a smooth pattern)."""
    u = np.linspace(-0.2, 0.2, W, dtype=np.float32)
    x, y = np.meshgrid(u, u, indexing="ij")
    z = np.zeros_like(x)
    blk = slice(H // 3, 2 * H // 3)
    z[blk, blk] = 0.1
    x = x.copy()
    x[blk, blk] += shift
    pts = np.stack([x, y, z], -1)
    rgb = np.stack([0.5 + 2.0 * x, 0.5 - 2.0 * y, 0.2 + 5.0 * z], -1).clip(0, 1).astype(np.float32)
    return pts, rgb


def _gt_render(pts: np.ndarray, rgb: np.ndarray, rig) -> np.ndarray:
    n = pts.shape[0] * pts.shape[1]
    g = Gaussians(means=jnp.asarray(pts.reshape(n, 3)), quats=jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (n, 1)),
                  scales=jnp.full((n, 3), 0.02), opacities=jnp.full((n,), 0.95), colors=jnp.asarray(rgb.reshape(n, 3)))
    return np.asarray(render(g, rig, HS, WS, jnp.zeros(3), backend="tiled").rgb)


@pytest.fixture(scope="module")
def tok():
    return language.Tokenizer(SENTENCES, max_len=8)


@pytest.fixture(scope="module")
def batch(tok):
    ring = cameras.named_rig("surround8", HS, WS)
    rig = geo.Rig(K=ring.K[np.array(VIEWS)], cam2world=ring.cam2world[np.array(VIEWS)])
    p0, c0 = _scene(0.0)
    p1, c1 = _scene(0.06)
    sup, nxt = _gt_render(p0, c0, rig), _gt_render(p1, c1, rig)
    ids, mask = tok.encode_batch(SENTENCES)
    quat = np.asarray(geo.euler_xyz_to_quat(jnp.asarray([[180.0, 0, 30.0], [180.0, 0, -40.0]]), degrees=True))
    b = dict(rgb=np.stack([c0, c0]), points=np.stack([p0, p0]), valid=np.ones((B, H, W), bool),
             proprio=np.array([[1.0, 0.04, 0.04, 1.0], [0.0, 0.0, 0.0, 0.5]], np.float32), lang_ids=ids,
             lang_mask=mask, action_pos=np.array([[0.05, 0.0, 0.15], [-0.05, 0.05, 0.2]], np.float32),
             action_quat=quat, action_grip=np.array([0, 1], np.int32), action_coll=np.array([1, 0], np.int32),
             sup_rgb=np.stack([sup, sup]), sup_K=np.stack([np.asarray(rig.K)] * B),
             sup_cam2world=np.stack([np.asarray(rig.cam2world)] * B), next_sup_rgb=np.stack([nxt, nxt]))
    return {k: jnp.asarray(v) for k, v in b.items()}


def _cfg(tok, **kw):
    # augment on: the cameras must move with the scene; dropout off (the test config)
    return policy_model("test", vocab_size=tok.vocab_size, distill="none", lr=1e-2, weight_decay=0.0, augment=True,
                        total_steps=STEPS, **{**AUX_SIZES, **kw})


# ------------------------------------------------------------------------------------------------ GNFactor parts
def _quadrature_numpy(sigma, rgb, t, far):
    R, S = sigma.shape
    out, depth = np.zeros((R, 3)), np.zeros(R)
    for r in range(R):
        T = 1.0
        for i in range(S):
            delta = (t[r, i + 1] if i + 1 < S else far) - t[r, i]
            a = 1.0 - np.exp(-sigma[r, i] * delta)
            out[r] += T * a * rgb[r, i]
            depth[r] += T * a * t[r, i]
            T *= 1.0 - a
    return out, depth


def test_quadrature_matches_dense_numpy_reference():
    rng = np.random.default_rng(0)
    R, S, near, far = 7, 12, 0.4, 1.8
    t = np.sort(rng.uniform(near, far, (R, S)), -1).astype(np.float32)
    sigma = rng.exponential(3.0, (R, S)).astype(np.float32)
    sigma[0] = 0.0  # an empty ray
    sigma[1, 3] = 500.0  # an opaque sample: nothing behind it is seen
    rgb = rng.uniform(0, 1, (R, S, 3)).astype(np.float32)
    vr = jax.jit(volume_render, static_argnums=3)
    got = vr(jnp.asarray(sigma), jnp.asarray(rgb), jnp.asarray(t), far)
    want_rgb, want_depth = _quadrature_numpy(sigma.astype(np.float64), rgb.astype(np.float64), t.astype(np.float64),
                                             far)
    np.testing.assert_allclose(np.asarray(got["rgb"]), want_rgb, atol=2e-6)
    np.testing.assert_allclose(np.asarray(got["depth"]), want_depth, atol=1e-5)
    assert float(got["acc"][0]) == 0.0
    np.testing.assert_allclose(np.asarray(got["rgb"][1]), want_rgb[1], atol=2e-6)
    assert float(jnp.sum(got["weights"][1, 4:])) < 1e-6 and float(got["acc"][1]) == pytest.approx(1.0, abs=1e-6)
    # constant density on evenly spaced samples: accumulated opacity 1 - exp(-sigma (far - near))
    tt = np.linspace(near, far, S, endpoint=False, dtype=np.float32)[None]
    c = volume_render(jnp.full((1, S), 0.7), jnp.ones((1, S, 3)), jnp.asarray(tt), far)  # eager: 6 small ops
    np.testing.assert_allclose(float(c["acc"][0]), 1 - np.exp(-0.7 * (far - near)), rtol=1e-5)


def test_ray_samples_and_pixel_rays():
    key = jax.random.key(0)
    t = jax.jit(stratified_samples, static_argnums=(1, 2, 3, 4))(key, 5, 8, 0.4, 1.8)
    assert t.shape == (5, 8) and bool(jnp.all(jnp.diff(t, axis=-1) > 0)) and float(t.min()) >= 0.4
    w = jnp.zeros((5, 8)).at[:, 2].set(1.0)  # all weight in bin 2: importance samples fall inside it
    f = jax.jit(fine_samples, static_argnums=(3, 4, 5, 6))(key, w, jnp.full((5,), 1.0), 6, 3, 0.4, 1.8)
    lo, hi = 0.4 + 1.4 * 2 / 8, 0.4 + 1.4 * 3 / 8
    assert f.shape == (5, 9) and float(jnp.mean((f[:, :6] >= lo) & (f[:, :6] <= hi))) > 0.95
    assert float(jnp.max(jnp.abs(f[:, 6:] - 1.0))) < 0.06
    rig = cameras.named_rig("surround8", HS, WS)
    pix = jnp.array([0, 17, 255])
    o, d = jax.jit(pixel_rays, static_argnums=3)(rig.K[1], rig.cam2world[1], pix, WS)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=-1), 1.0, rtol=1e-5)
    uv, _ = geo.project(o + 0.9 * d, rig.K[1], rig.cam2world[1])
    want = np.stack([np.asarray(pix) % WS + 0.5, np.asarray(pix) // WS + 0.5], -1)
    np.testing.assert_allclose(np.asarray(uv), want, atol=1e-3)


# ------------------------------------------------------------------------------------------------ ManiGaussian parts
def test_gaussian_regressor_render_matches_splat_reference():
    bounds = policy_model("test").bounds_array
    reg = GaussianRegressor(8, bounds, hidden=32, n_blocks=2, combine_layer=2, rngs=nnx.Rngs(3))
    p, _ = _scene(0.0)
    pts = jnp.asarray(p.reshape(1, -1, 3))
    d0 = jax.random.normal(jax.random.key(1), (1, 16, 16, 16, 8))
    mask = jnp.ones(pts.shape[:2], bool).at[0, :10].set(False)
    graphdef, state = nnx.split(reg)

    @jax.jit  # one program each (eager splatting dispatches dozens of small ones)
    def both(state, pts, d0, mask):
        g, params, _ = nnx.merge(graphdef, state)(pts, d0, mask)
        g1 = jax.tree.map(lambda a: a[0], g)
        tiled = render(g1, rig, HS, WS, jnp.zeros(3), backend="tiled", tile_capacity=512).rgb
        dense = render_dense(g1, rig.K, rig.cam2world, HS, WS, jnp.zeros(3)).rgb
        return g, params, tiled, dense

    ring = cameras.named_rig("surround8", HS, WS)
    rig = geo.Rig(K=jnp.asarray(ring.K[:2]), cam2world=jnp.asarray(ring.cam2world[:2]))
    g, params, tiled, dense = both(state, pts, d0, mask)
    n = pts.shape[1]
    assert g.colors.shape == (1, n, 4, 3) and params.shape == (1, n, 23)  # SH degree 1, the official 23 raw outputs
    assert float(g.scales.max()) <= 0.05 + 1e-7 and float(g.scales.min()) > 0
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g.quats), axis=-1), 1.0, rtol=1e-5)
    assert float(jnp.max(g.opacities[0, :10])) == 0.0 and 0 < float(g.opacities[0, 10:].min())
    assert float(jnp.mean(jnp.sum(dense, -1) > 0.05)) > 0.3  # the render covers the view
    np.testing.assert_allclose(np.asarray(tiled), np.asarray(dense), atol=1e-4)


# ------------------------------------------------------------------------------------------------ training
def _run(cfg, batch, steps):
    model = PolicyModel(cfg, rngs=nnx.Rngs(0))
    graphdef, state = ts_mod.init_train_state(model, cfg)
    p0 = jax.tree.map(jnp.copy, state.params)
    step = jax.jit(ts_mod.make_train_step(graphdef, cfg).pure, compiler_options=FAST)
    rows = []
    for _ in range(steps):
        state, m = step(state, batch, jax.random.key(0), None)
        rows.append({k: float(v) for k, v in jax.device_get(m).items()})
    return p0, state.params, rows


@pytest.mark.parametrize("aux", ["manigaussian", "gnfactor"])
def test_aux_loss_falls_and_aux_params_move(tok, batch, aux):
    cfg = _cfg(tok, aux=aux, aux_weight=1.0)
    ts_mod.validate_batch(jax.device_get(batch), cfg)
    p0, p1, rows = _run(cfg, batch, STEPS)
    first = np.mean([r["aux_rgb"] for r in rows[:3]])
    last = np.mean([r["aux_rgb"] for r in rows[-3:]])
    print(f"{aux}: aux_rgb {first:.4f} -> {last:.4f} ({100 * (1 - last / first):.0f}% lower)")
    assert np.isfinite(last) and last <= 0.7 * first
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), p0["aux_head"], p1["aux_head"])
    leaves = jax.tree.leaves(moved)
    assert len(leaves) > 10 and min(leaves) > 0.0
    if aux == "manigaussian":
        assert all(r["aux_dyna_on"] == 1.0 for r in rows)
        assert rows[-1]["aux_dyna"] < rows[0]["aux_dyna"]


def _loss(cfg, batch, seed=0):
    """compute_loss of a fresh policy (init seed ``seed``) at step 0: (loss, metrics)."""
    graphdef, state = ts_mod.init_train_state(PolicyModel(cfg, rngs=nnx.Rngs(seed)), cfg)
    fn = jax.jit(functools.partial(ts_mod.compute_loss, graphdef=graphdef, teacher_graphdef=None, cfg=cfg),
                 compiler_options=FAST)
    loss, (m, _) = fn(state.params, state.rest, None, batch, jax.random.key(5), jnp.zeros((), jnp.int32))
    return float(loss), {k: float(v) for k, v in jax.device_get(m).items()}


def test_aux_weight_zero_gives_peract_action_loss(tok, batch):
    """With aux_weight 0 the loss is PerAct's: the same initial policy parameters (the branch is built last) and
    the same augmentation and dropout draws (its key is folded in, not split off)."""
    peract = {k: v for k, v in batch.items() if not k.startswith(("sup_", "next_sup"))}
    base_loss, base = _loss(_cfg(tok), peract)
    aux_loss, aux = _loss(_cfg(tok, aux="manigaussian", aux_weight=0.0), batch)
    assert aux_loss == base_loss and aux["loss_action"] == base["loss_action"]
    for k in ("loss_trans", "loss_rot", "loss_grip", "loss_coll", "aug_ok"):
        assert aux[k] == base[k], k
    assert base["aug_ok"] == 1.0 and aux["aux"] > 0  # the augmentation was drawn and the branch ran
