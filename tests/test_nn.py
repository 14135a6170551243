"""Shape, gradient and hand-checked numeric tests of the network blocks in gem3d_jax.nn (CPU, tiny sizes)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax import train_utils
from gem3d_jax.nn import (
    MLP,
    SPD,
    AttentionBlock,
    DeformableCrossAttention3D,
    MLPRes,
    MultiHeadAttention,
    ResNetFC,
    SkipTransformer,
    SmallCNN,
    UNet3D,
    count_params,
    log_spaced,
    masked_softmax,
    pe_dim,
    positional_encoding,
)

# Compile fast on the 2-core CPU: XLA's CPU compile time dominates these tests (5x less with these options).
FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
cjit = functools.partial(jax.jit, compiler_options=FAST)
BOUNDS = np.array([[-0.32, -0.32, -0.04], [0.32, 0.32, 0.60]], np.float32)


build = train_utils.build_module  # one compiled init instead of one eager compile per parameter shape


def _apply(module, fn, *args):
    """fn(module, *args) under jit (one compile instead of one per eager op)."""
    g, st = nnx.split(module)
    return cjit(lambda s, *a: fn(nnx.merge(g, s), *a))(st, *args)


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


def _grads(module, fn, *args):
    """Gradients of sum(fn(module, *args)) w.r.t. the module's Params, jitted."""
    g, p, rest = nnx.split(module, nnx.Param, ...)

    @cjit
    def run(p, *a):
        return jax.grad(lambda q: jnp.sum(fn(nnx.merge(g, q, rest), *a)))(p)

    return run(p, *args)


def test_layers_shapes_and_pe():
    x = jnp.ones((2, 5, 3))
    mlp = build(lambda: MLP(3, [8, 8], 4, rngs=nnx.Rngs(0)))
    assert _apply(mlp, lambda m, a: m(a), x).shape == (2, 5, 4)
    res = build(lambda: MLPRes(3, 8, 6, rngs=nnx.Rngs(1)))
    assert _apply(res, lambda m, a: m(a), x).shape == (2, 5, 6)
    same = nnx.eval_shape(lambda: MLPRes(6, 8, 6, rngs=nnx.Rngs(1)))
    assert same.shortcut is None
    pe = cjit(lambda a: positional_encoding(a, 6, 1.5))(x)
    assert pe.shape == (2, 5, 39) and pe_dim(3, 6) == 39
    # [x, sin(1.5 x), ...]: first 3 entries are the input, then sin of the lowest frequency.
    np.testing.assert_allclose(pe[0, 0, :3], 1.0)
    np.testing.assert_allclose(pe[0, 0, 3], math.sin(1.5), rtol=1e-6)
    assert count_params(mlp) == (3 * 8 + 8) + (8 * 8 + 8) + (8 * 4 + 4)
    with pytest.raises(KeyError):
        nnx.eval_shape(lambda: MLP(3, [4], 2, act="nope", rngs=nnx.Rngs(0))(x))


def test_log_spaced_values():
    x = jnp.array([-7.0, 0.0, 1.0, 7.0])
    # sign(x) log2(|x| + 1) / log2(8): 7 -> 1, 1 -> 1/3.
    np.testing.assert_allclose(cjit(log_spaced)(x), [-1.0, 0.0, 1.0 / 3.0, 1.0], rtol=1e-6)


def test_attention_matches_naive_reference_and_masks():
    rng = np.random.default_rng(0)
    attn = build(lambda: MultiHeadAttention(8, 6, num_heads=2, head_dim=4, out_dim=8, rngs=nnx.Rngs(0)))
    q = jnp.asarray(rng.standard_normal((1, 3, 8)), jnp.float32)
    kv = jnp.asarray(rng.standard_normal((1, 5, 6)), jnp.float32)
    mask = jnp.array([[True, True, False, True, False]])
    out = _apply(attn, lambda m, a, b, c: m(a, b, c), q, kv, mask)
    # naive reference
    wq = np.asarray(attn.to_q.kernel[...])
    wkv = np.asarray(attn.to_kv.kernel[...]).reshape(6, 2, 2, 4)
    qh = (np.asarray(q[0]) @ wq).reshape(3, 2, 4)
    kh = np.einsum("nc,chd->nhd", np.asarray(kv[0]), wkv[:, 0])
    vh = np.einsum("nc,chd->nhd", np.asarray(kv[0]), wkv[:, 1])
    ref = np.zeros((3, 2, 4))
    for h in range(2):
        lg = qh[:, h] @ kh[:, h].T / 2.0
        lg[:, ~np.asarray(mask[0])] = -np.inf
        a = np.exp(lg - lg.max(1, keepdims=True))
        a /= a.sum(1, keepdims=True)
        ref[:, h] = a @ vh[:, h]
    ref = ref.reshape(3, 8) @ np.asarray(attn.to_out.kernel[...]) + np.asarray(attn.to_out.bias[...])
    np.testing.assert_allclose(np.asarray(out[0]), ref, rtol=1e-4, atol=1e-5)
    # A query with nothing to attend to gets zeros, not NaN.
    z = cjit(masked_softmax)(jnp.zeros((2, 3)), jnp.array([[False] * 3, [True, False, True]]))
    np.testing.assert_allclose(z, [[0, 0, 0], [0.5, 0, 0.5]])


def test_attention_block_grads():
    blk = build(lambda: AttentionBlock(16, 8, 4, rngs=nnx.Rngs(0)))
    x = jnp.ones((2, 3, 16))
    ctx = jnp.asarray(np.random.default_rng(1).standard_normal((2, 7, 8)), jnp.float32)
    grads = _grads(blk, lambda m, a, c: m(a, c) ** 2, x, ctx)
    assert _finite(grads)
    assert float(jnp.abs(grads["attn"]["to_kv"]["kernel"][...]).sum()) > 0


# ---------------------------------------------------------------------------------------------------------------
# Deformable cross-attention


@pytest.fixture(scope="module")
def dca_setup():
    rng = np.random.default_rng(0)
    dca = build(lambda: DeformableCrossAttention3D(16, 8, num_heads=2, num_points=4, offset_range=1.0,
                                                   rngs=nnx.Rngs(0)))
    vol = jnp.asarray(rng.standard_normal((2, 8, 8, 8, 8)), jnp.float32)
    d = 2
    ijk = np.stack(np.meshgrid(*[np.arange(d)] * 3, indexing="ij"), -1).reshape(-1, 3)
    cell = (BOUNDS[1] - BOUNDS[0]) / d
    ref = jnp.asarray(BOUNDS[0] + (ijk + 0.5) * cell, jnp.float32)
    q = jnp.asarray(rng.standard_normal((2, d ** 3, 16)), jnp.float32)
    return dca, vol, ref, q, cell


def test_dca_shapes_bounds_and_grads(dca_setup):
    dca, vol, ref, q, cell = dca_setup
    out, aux = _apply(dca, lambda m, a, r, v: m(a, r, v, BOUNDS, cell), q, ref, vol)
    assert out.shape == q.shape
    assert aux["sample_points"].shape == (2, 8, 2, 4, 3)
    # Every sample lies within offset_range coarse cells of its reference, per axis.
    disp = np.abs(np.asarray(aux["sample_points"]) - np.asarray(ref)[None, :, None, None, :])
    assert np.all(disp <= 1.0 * cell + 1e-6)
    # Attention weights sum to 1/K over the K samples (the paper's extra 1/N_p).
    np.testing.assert_allclose(np.asarray(aux["attn"]).sum(-1), 1.0 / 4, rtol=1e-5)
    grads = _grads(dca, lambda m, a, r, v: m(a, r, v, BOUNDS, cell)[0] ** 2, q, ref, vol)
    assert _finite(grads)
    for name in ("offsets", "to_q", "to_kv", "to_out"):
        assert float(jnp.abs(grads[name]["kernel"][...]).sum()) > 0, name
    assert float(jnp.abs(grads["cpb"]["fc2"]["kernel"][...]).sum()) > 0


def test_dca_zero_offsets_reduce_to_reference_value(dca_setup):
    """Zero offsets + zero positional bias: all K samples sit on the reference point, so the softmax is uniform and
    each head's output is (1/K) * v_h(F(ref)) (hand-checkable)."""
    dca, vol, ref, q, cell = dca_setup
    g, state = nnx.split(dca)
    m = nnx.merge(g, state)  # a copy to modify
    m.offsets.kernel.value = jnp.zeros_like(m.offsets.kernel[...])
    m.offsets.bias.value = jnp.zeros_like(m.offsets.bias[...])
    m.cpb.fc2.kernel.value = jnp.zeros_like(m.cpb.fc2.kernel[...])
    _, aux = _apply(m, lambda mm, a, r, v: mm(a, r, v, BOUNDS, cell), q, ref, vol)
    k = 4

    def value_at_ref(mm, v, r):
        f_ref = jax.vmap(lambda vv: geo.trilinear_sample(vv, r, BOUNDS))(v)  # (B, Q, C)
        return jnp.einsum("bqc,chd->bqhd", mm.norm_kv(f_ref), mm.to_kv.kernel[...].reshape(8, 2, 2, 8)[:, 1])

    v_ref = _apply(m, value_at_ref, vol, ref)
    np.testing.assert_allclose(np.asarray(aux["heads"]), np.asarray(v_ref) / k, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(aux["sample_points"]),
                               np.broadcast_to(np.asarray(ref)[None, :, None, None], (2, 8, 2, 4, 3)), atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# U-Net


@pytest.mark.parametrize("D", [16, 20])
def test_unet_any_size(D):
    unet = build(lambda: UNet3D(5, (4, 8, 8, 16), 8, rngs=nnx.Rngs(0)))  # 20 -> 10 -> 5 -> 3 -> 5 -> 10 -> 20
    x = jnp.asarray(np.random.default_rng(D).standard_normal((1, D, D, D, 5)), jnp.float32)
    g, st = nnx.split(unet)
    fwd = cjit(lambda s, a: nnx.merge(g, s)(a))
    y = fwd(st, x)
    assert y.shape == (1, D, D, D, 8) and _finite(y)
    if D == 20:
        grads = _grads(unet, lambda m, a: m(a) ** 2, x)
        assert _finite(grads)
        assert float(jnp.abs(grads["stem"]["conv"]["kernel"][...]).sum()) > 0
        assert float(jnp.abs(grads["downs"][2]["conv"]["kernel"][...]).sum()) > 0
    with pytest.raises(ValueError):
        nnx.eval_shape(lambda: unet(jnp.ones((D, D, D, 5))))


# ---------------------------------------------------------------------------------------------------------------
# SPD / skip-transformer


def test_spd_counts_bounds_and_grads():
    rng = np.random.default_rng(0)
    n, r, s = 20, 3, 0.02
    spd = build(lambda: SPD(6, r, s, dim=16, n_knn=4, rngs=nnx.Rngs(0)))
    parents = jnp.asarray(rng.uniform(-0.2, 0.2, (2, n, 3)), jnp.float32)
    feat = jnp.asarray(rng.standard_normal((2, n, 6)), jnp.float32)
    g, st = nnx.split(spd)
    fwd = cjit(lambda st, p, f, k: nnx.merge(g, st)(p, f, k, BOUNDS))
    child, ctx = fwd(st, parents, feat, None)
    assert child.shape == (2, r * n, 3) and ctx.shape == (2, r * n, 16)
    # Child c of parent i is row i * r + c and stays within disp_scale of it on every axis.
    disp = np.asarray(child).reshape(2, n, r, 3) - np.asarray(parents)[:, :, None, :]
    assert np.all(np.abs(disp) <= s + 1e-7)
    assert np.abs(disp).max() > 0
    # Stage 2 with the carried context.
    spd2 = build(lambda: SPD(6, 2, s / 2, dim=16, n_knn=4, rngs=nnx.Rngs(1)))
    child2, ctx2 = _apply(spd2, lambda m, c, k: m(c, jnp.zeros((2, r * n, 6)), k, BOUNDS), child, ctx)
    assert child2.shape == (2, 2 * r * n, 3) and ctx2.shape == (2, 2 * r * n, 16)
    grads = _grads(spd, lambda m, p, f: m(p, f, None, BOUNDS)[0] ** 2, parents, feat)
    assert _finite(grads)
    assert float(jnp.abs(grads["mlp_delta"]["layers"][1]["kernel"][...]).sum()) > 0
    assert float(jnp.abs(grads["skip_transformer"]["attn_fc1"]["kernel"][...]).sum()) > 0
    with pytest.raises(ValueError):
        nnx.eval_shape(lambda: SPD(6, 0, s, rngs=nnx.Rngs(0)))


def test_skip_transformer_shapes():
    st = build(lambda: SkipTransformer(8, dim=8, n_knn=3, rngs=nnx.Rngs(0)))
    pos = jnp.asarray(np.random.default_rng(0).standard_normal((1, 10, 3)), jnp.float32)
    y = _apply(st, lambda m, p: m(p, jnp.ones((1, 10, 8)), jnp.zeros((1, 10, 8))), pos)
    assert y.shape == (1, 10, 8) and _finite(y)


# ---------------------------------------------------------------------------------------------------------------
# ResNetFC and the 2D CNN


def test_resnetfc_blocks_start_as_identity():
    net = build(lambda: ResNetFC(5, 4, 16, 3, n_blocks=3, combine_layer=2, rngs=nnx.Rngs(0)))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 7, 5)), jnp.float32)
    z = jnp.asarray(np.random.default_rng(1).standard_normal((2, 7, 4)), jnp.float32)
    y = _apply(net, lambda m, a, b: m(a, b), x, z)
    assert y.shape == (2, 7, 3)
    # fc_1 is zero-initialised, so every block is the identity: y = lin_out(relu(lin_in x + sum_i lin_z[i] z)).
    ref = _apply(net, lambda m, a, b: m.lin_out(jax.nn.relu(m.lin_in(a) + m.lin_z[0](b) + m.lin_z[1](b))), x, z)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-5, atol=1e-5)
    grads = _grads(net, lambda m, a, b: m(a, b) ** 2, x, z)
    assert _finite(grads) and float(jnp.abs(grads["blocks"][0]["fc_1"]["kernel"][...]).sum()) > 0


def test_small_cnn_per_pixel_features():
    cnn = build(lambda: SmallCNN(out_dim=6, width=8, rngs=nnx.Rngs(0)))
    x = jnp.asarray(np.random.default_rng(0).random((2, 12, 10, 3)), jnp.float32)
    y = _apply(cnn, lambda m, a: m(a), x)
    assert y.shape == (2, 12, 10, 6) and _finite(y)
    grads = _grads(cnn, lambda m, a: m(a) ** 2, x)
    assert _finite(grads) and float(jnp.abs(grads["c1"]["kernel"][...]).sum()) > 0


def test_fast_convs_equal_flax_convs():
    """PatchConv3D = nnx.Conv(k=stride=p, VALID), PatchConvTranspose3D = nnx.ConvTranspose(k=stride=p, VALID) and
    conv3d_same's 'shift' = its 'lax' path (nnx.Conv SAME), on random inputs with shared kernels, values and grads."""
    from gem3d_jax.nn.layers import PatchConv3D, PatchConvTranspose3D, conv3d_same

    rngs = nnx.Rngs(0)
    x = jax.random.normal(jax.random.key(1), (2, 8, 8, 8, 3))
    pc = PatchConv3D(3, 5, 4, rngs=rngs)
    ref = nnx.Conv(3, 5, (4, 4, 4), strides=4, padding="VALID", rngs=rngs)
    ref.kernel.value, ref.bias.value = pc.kernel[...], pc.bias[...] + 0.1
    pc.bias.value = ref.bias[...]
    np.testing.assert_allclose(np.asarray(pc(x)), np.asarray(ref(x)), atol=1e-5)

    g = jax.random.normal(jax.random.key(2), (2, 2, 2, 2, 3))
    pt = PatchConvTranspose3D(3, 5, 4, rngs=rngs)
    reft = nnx.ConvTranspose(3, 5, (4, 4, 4), strides=4, padding="VALID", rngs=rngs)
    reft.kernel.value, reft.bias.value = pt.kernel[...], pt.bias[...]
    np.testing.assert_allclose(np.asarray(pt(g)), np.asarray(reft(g)), atol=1e-5)

    for k in (1, 2, 3):
        w = jax.random.normal(jax.random.key(3 + k), (k, k, k, 3, 4))
        a, b = conv3d_same(x, w, "shift"), conv3d_same(x, w, "lax")
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
        ga = jax.grad(lambda xx, ww: jnp.sum(jnp.sin(conv3d_same(xx, ww, "shift"))), (0, 1))(x, w)
        gb = jax.grad(lambda xx, ww: jnp.sum(jnp.sin(conv3d_same(xx, ww, "lax"))), (0, 1))(x, w)
        for u, v in zip(ga, gb):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=1e-3, rtol=1e-4)
    # dilated 3^3 kernels: the same on both paths, and a tap reaches exactly `dilation` voxels away
    w = jax.random.normal(jax.random.key(9), (3, 3, 3, 3, 4))
    for d in (2, 3):
        a, b = conv3d_same(x, w, "shift", d), conv3d_same(x, w, "lax", d)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
        ga = jax.grad(lambda ww: jnp.sum(jnp.sin(conv3d_same(x, ww, "shift", d))))(w)
        gb = jax.grad(lambda ww: jnp.sum(jnp.sin(conv3d_same(x, ww, "lax", d))))(w)
        np.testing.assert_allclose(np.asarray(ga), np.asarray(gb), atol=1e-3, rtol=1e-4)
        e = jnp.zeros((1, 8, 8, 8, 3)).at[0, 4, 4, 4].set(1.0)
        hit = np.abs(np.asarray(conv3d_same(e, w, "shift", d))[0]).sum(-1) > 0
        assert hit[4 - d, 4, 4] and hit[4 + d, 4, 4] and not hit[4 - 1, 4, 4] and hit.sum() == 27
    # 's2b' (the dilated kernel as an undilated one on d^3 sub-grids) = 'lax', values and grads, on grids that d
    # divides (d = 2 on 8) and does not (d = 3 on 8, 7 x 8 x 5: zero-padded to a multiple, then cropped)
    xo = jax.random.normal(jax.random.key(11), (2, 7, 8, 5, 3))
    for xx, d in ((x, 2), (x, 3), (xo, 2), (xo, 3), (x, 1)):
        a, b = conv3d_same(xx, w, "s2b", d), conv3d_same(xx, w, "lax", d)
        assert a.shape == b.shape == xx.shape[:4] + (4,)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
        ga = jax.grad(lambda u, ww: jnp.sum(jnp.sin(conv3d_same(u, ww, "s2b", d))), (0, 1))(xx, w)
        gb = jax.grad(lambda u, ww: jnp.sum(jnp.sin(conv3d_same(u, ww, "lax", d))), (0, 1))(xx, w)
        for u, v in zip(ga, gb):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=1e-3, rtol=1e-4)
    with pytest.raises(ValueError, match="'nope'"):
        conv3d_same(x, w, "nope")
    with pytest.raises(ValueError, match="dilation must be an int >= 1, got 0"):
        conv3d_same(x, w, "shift", 0)


def test_bench_conv3d_tables_each_path_and_refuses_bad_flags(tmp_path, capsys):
    """benchmarks.bench_conv3d (the head's convolution per path) at a CPU-sized shape: one row per dtype x dilation x
    path, each timed, and argparse errors that name the bad value."""
    import json

    from benchmarks import bench_conv3d

    out = tmp_path / "conv.md"
    assert bench_conv3d.main(["--batch", "1", "--grid", "8", "--channels", "2", "--dilations", "2",
                              "--impls", "lax,s2b", "--dtypes", "float32", "--max-s", "0.05", "--out", str(out)]) == 0
    rows = json.loads((tmp_path / "conv.json").read_text())["rows"]
    assert [(r["dilation"], r["impl"]) for r in rows] == [(2, "lax"), (2, "s2b")]
    assert all(r["ms"] > 0 and r["reps"] >= 3 for r in rows)
    assert "| float32 | 2 | s2b |" in out.read_text()
    assert bench_conv3d.conv_flops(1, 8, 2, 2) == 2 * 512 * 27 * 4
    for argv, name in ((["--impls", "foo"], "'foo'"), (["--dilations", "0"], "'0'"), (["--grid", "0"], "got 0")):
        capsys.readouterr()
        with pytest.raises(SystemExit):
            bench_conv3d.main(argv)
        assert name in capsys.readouterr().err
