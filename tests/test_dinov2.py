"""DINOv2 ViT in NNX against timm's reference outputs (committed fixture; no torch needed), the state-dict
converter's error handling, and the DINOv2 option of the 3D extractor (frozen, excluded from training)."""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from gem3d_jax.nn.dinov2 import DinoV2ViTS14, _resample_grid, load_dinov2_file, load_dinov2_state_dict
from gem3d_jax.pretrain import Encoder2DConfig, Extractor3D, GEM3DConfig, trainable_filter
from experiments.configs import gem3d_model

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "dinov2_small.npz")
FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
cjit = functools.partial(jax.jit, compiler_options=FAST)


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURE) as f:
        data = {k: f[k] for k in f.files}
    sd = {k[3:]: v for k, v in data.items() if k.startswith("sd/")}
    depth, dim, heads, patch, img = (int(x) for x in data["config"])
    return data, sd, dict(depth=depth, dim=dim, num_heads=heads, patch_size=patch, img_size=img)


@pytest.fixture(scope="module")
def loaded(fixture):
    _, sd, arch = fixture
    model = nnx.eval_shape(lambda: DinoV2ViTS14(**arch, rngs=nnx.Rngs(0)))  # abstract: the loader fills it
    return load_dinov2_state_dict(sd, model)


def _tokens(out):
    b = out["cls"].shape[0]
    return jnp.concatenate([out["cls"][:, None], out["patch_tokens"].reshape(b, -1, out["cls"].shape[-1])], 1)


def test_fixture_is_small():
    assert os.path.getsize(FIXTURE) < 2 * 1024 * 1024


def test_matches_timm_at_native_and_resampled_size(fixture, loaded):
    data, _, _ = fixture
    g, st = nnx.split(loaded)
    fwd = cjit(lambda s, x: _tokens(nnx.merge(g, s)(x)))
    with jax.default_matmul_precision("highest"):
        for name in ("a", "b"):  # a: 28 x 28 (the stored 2 x 2 grid); b: 42 x 56 (resampled to 3 x 4)
            got = np.asarray(fwd(st, jnp.asarray(data[f"x_{name}"])))
            ref = data[f"out_{name}"]
            assert got.shape == ref.shape
            assert np.abs(got - ref).max() < 1e-4, (name, np.abs(got - ref).max())


def test_official_pos_embed_interpolation(fixture):
    data, sd, arch = fixture
    m = arch["img_size"] // arch["patch_size"]
    grid = jnp.asarray(sd["pos_embed"][0, 1:].reshape(m, m, -1))
    for gh, gw in ((3, 4), (5, 5)):
        got = np.asarray(cjit(lambda x: _resample_grid(x, gh, gw, "dinov2"))(grid))
        np.testing.assert_allclose(got, data[f"pos_dinov2_{gh}x{gw}"], atol=1e-5)


def test_load_file_infers_architecture(tmp_path, fixture):
    data, sd, arch = fixture
    path = tmp_path / "w.npz"
    np.savez(path, **{("module." + k): v for k, v in sd.items()}, mask_token=np.zeros((1, arch["dim"]), np.float32))
    model = load_dinov2_file(path, num_heads=arch["num_heads"])
    assert (model.depth, model.dim, model.patch_size, model.num_heads) == (2, 96, 14, 6)
    np.testing.assert_array_equal(np.asarray(model.blocks[1].ls2[...]), sd["blocks.1.ls2.gamma"])
    # Linear weights are transposed from torch's (out, in) layout.
    np.testing.assert_array_equal(np.asarray(model.blocks[0].attn.qkv.kernel[...]), sd["blocks.0.attn.qkv.weight"].T)
    with pytest.raises(FileNotFoundError):
        load_dinov2_file(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="unknown weights file"):
        (tmp_path / "w.bin2").write_bytes(b"")
        load_dinov2_file(tmp_path / "w.bin2")


def test_converter_errors_name_the_key(fixture):
    _, sd, arch = fixture

    def fresh():
        return nnx.eval_shape(lambda: DinoV2ViTS14(**arch, rngs=nnx.Rngs(0)))

    missing = {k: v for k, v in sd.items() if k != "blocks.1.mlp.fc2.bias"}
    with pytest.raises(KeyError, match="blocks.1.mlp.fc2.bias"):
        load_dinov2_state_dict(missing, fresh())
    wrong = dict(sd, **{"norm.weight": np.ones((7,), np.float32)})
    with pytest.raises(ValueError, match="norm.weight"):
        load_dinov2_state_dict(wrong, fresh())
    with pytest.raises(ValueError, match="reg_token"):
        load_dinov2_state_dict(dict(sd, reg_token=np.zeros((1, 4, 96), np.float32)), fresh())
    with pytest.raises(ValueError, match="blocks.2"):
        load_dinov2_state_dict(dict(sd, **{"blocks.2.norm1.weight": np.ones((96,), np.float32)}), fresh())
    nan = dict(sd, cls_token=np.full((1, 1, 96), np.nan, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        load_dinov2_state_dict(nan, fresh())


def test_extractor_with_frozen_dinov2(loaded):
    cfg = gem3d_model("test")
    ecfg = dataclasses.replace(cfg.extractor, encoder2d=Encoder2DConfig(kind="dinov2", dino_image_size=28))
    g0, st0 = nnx.split(loaded)

    def ctor():
        return Extractor3D(ecfg, dino=nnx.merge(g0, st0), rngs=nnx.Rngs(0))

    gx, _ = nnx.split(nnx.eval_shape(ctor))
    ext = nnx.merge(gx, cjit(lambda: nnx.state(ctor()))())  # built in one jit: eager init is slow on CPU
    filt = trainable_filter(ecfg)
    g, params, rest = nnx.split(ext, filt, ...)
    param_paths = ["/".join(map(str, k)) for k, _ in nnx.to_flat_state(params)]
    rest_paths = ["/".join(map(str, k)) for k, _ in nnx.to_flat_state(rest)]
    assert not any("vit" in p for p in param_paths) and any("unet" in p for p in param_paths)
    assert any(p.startswith("encoder2d/vit/blocks") for p in rest_paths)
    rng = np.random.default_rng(0)
    rgb = jnp.asarray(rng.random((1, 12, 12, 3)), jnp.float32)
    pts = jnp.asarray(rng.uniform(-0.2, 0.2, (1, 12, 12, 3)), jnp.float32)
    valid = jnp.ones((1, 12, 12), bool)

    @cjit
    def run(p, r):
        m = nnx.merge(g, p, r)
        feats = m.encoder2d(rgb)
        loss, grads = jax.value_and_grad(lambda q: jnp.sum(nnx.merge(g, q, r)(rgb, pts, valid)[0] ** 2))(p)
        return feats, grads

    feats, grads = run(params, rest)
    assert feats.shape == (1, 12, 12, 96)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["unet"]["stem"]["conv"]["kernel"][...]).sum()) > 0
    # The whole GEM3D config with a non-frozen ViT trains it.
    ecfg2 = dataclasses.replace(ecfg, encoder2d=Encoder2DConfig(kind="dinov2", dino_freeze=False))
    assert trainable_filter(ecfg2) is nnx.Param
