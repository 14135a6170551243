"""Tests of the GEM3D policy: tokenizer, encoder, PerceiverIO, heads, distillation, train step, agent core.

Tiny shapes on CPU (experiments.configs.policy_model("test"): D=16, p=4 -> 64 tokens, 32 latents x 64, depth 1). The frozen teacher is
a tiny stand-in with the ``Extractor3D`` call signature (rgb, points, valid) -> (F (B, D, D, D, 128), aux).
Jitted functions are built once per module (fixtures) and reused.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from gem3d_jax import geometry as geo
from gem3d_jax.policy import agent_core, distill, labels as lab, language, train_step as ts_mod
from gem3d_jax.policy.encoder import ObservationEncoder, VoxelEncoder, proprio_features
from gem3d_jax.policy.heads import ActionMLP, TranslationHead, spatial_softmax_3d
from gem3d_jax.policy.model import PolicyConfig, PolicyModel
from gem3d_jax.policy.perceiver import PerceiverIO, fan_in_uniform
from experiments.configs import policy_model
from gem3d_jax import config as config_lib

SENTENCES = ["close the red jar", "take the steak off the grill", "turn left tap", "put the phone on the base"]
H = W = 12
B = 2
OVERFIT_STEPS = 60  # at lr 3e-3 the two samples are fitted after ~30 steps


class StandInExtractor(nnx.Module):
    """Tiny teacher with Extractor3D's call signature: occupancy volume -> Conv3D 1x1 -> (B, D, D, D, 128)."""

    def __init__(self, D: int, bounds, dim: int = 128, *, rngs: nnx.Rngs):
        self.D = D
        self.bounds = tuple(float(x) for x in np.asarray(bounds).reshape(-1))
        self.conv = nnx.Conv(10, dim, (1, 1, 1), kernel_init=fan_in_uniform, rngs=rngs)

    def __call__(self, rgb, points, valid):
        b = points.shape[0]
        bnd = jnp.asarray(self.bounds, jnp.float32).reshape(2, 3)
        vol = jax.vmap(lambda p, c, m: geo.occupancy_volume(p, c, m, bnd, self.D))(
            points.reshape(b, -1, 3), rgb.reshape(b, -1, 3), valid.reshape(b, -1))
        return jnp.tanh(self.conv(vol)), {}


def _scene(rng: np.random.Generator, bounds: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic front-view cloud (H, W, 3): a table plane plus a blob around ``target``; colours (H, W, 3)."""
    lo, hi = bounds
    pts = rng.uniform(lo, hi, size=(H, W, 3)).astype(np.float32)
    pts[: H // 2, :, 2] = 0.0  # table top
    pts[H // 2:] = target + rng.normal(0, 0.03, size=(H - H // 2, W, 3)).astype(np.float32)
    rgb = rng.uniform(0, 1, size=(H, W, 3)).astype(np.float32)
    return pts, rgb


def make_batch(cfg: PolicyConfig, tok: language.Tokenizer, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    bnd = cfg.bounds_array
    targets = np.array([[0.10, -0.05, 0.12], [-0.12, 0.08, 0.20]], np.float32)[:B]
    eulers = np.array([[180.0, 0.0, 30.0], [175.0, 10.0, -60.0]], np.float32)[:B]
    quats = np.asarray(geo.euler_xyz_to_quat(jnp.asarray(eulers), degrees=True))
    scenes = [_scene(rng, bnd, t) for t in targets]
    nexts = [_scene(rng, bnd, t + np.array([0, 0, 0.1], np.float32)) for t in targets]
    ids, mask = tok.encode_batch(SENTENCES[:B])
    return dict(
        rgb=np.stack([s[1] for s in scenes]), points=np.stack([s[0] for s in scenes]),
        valid=np.ones((B, H, W), bool),
        next_rgb=np.stack([s[1] for s in nexts]), next_points=np.stack([s[0] for s in nexts]),
        next_valid=np.ones((B, H, W), bool),
        proprio=np.array([[1.0, 0.04, 0.04, 1.0], [0.0, 0.0, 0.0, 0.5]], np.float32)[:B],
        lang_ids=ids, lang_mask=mask,
        action_pos=targets, action_quat=quats,
        action_grip=np.array([0, 1], np.int32)[:B], action_coll=np.array([1, 0], np.int32)[:B],
    )


@pytest.fixture(scope="module")
def tok():
    return language.Tokenizer(SENTENCES, max_len=8)


@pytest.fixture(scope="module")
def cfg(tok):
    # augment off: the overfit check below is about fitting the labels; augmentation is tested on its own.
    # weight_decay 0: then Adam's first update is -lr * sign(grad) elementwise, so "every parameter moved in step 1"
    # is "every parameter had a nonzero gradient".
    return policy_model("test", vocab_size=tok.vocab_size, lr=3e-3, weight_decay=0.0, augment=False,
                             total_steps=OVERFIT_STEPS)


@pytest.fixture(scope="module")
def batch(cfg, tok):
    return {k: jnp.asarray(v) for k, v in make_batch(cfg, tok).items()}


@pytest.fixture(scope="module")
def teacher(cfg):
    t = StandInExtractor(cfg.D, cfg.bounds, cfg.teacher_dim, rngs=nnx.Rngs(7))
    return nnx.split(t)


@pytest.fixture(scope="module")
def init(cfg):
    """One initialised policy shared by the tests (its TrainState is copied before a donating step eats it)."""
    model = PolicyModel(cfg, rngs=nnx.Rngs(0))
    graphdef, state = ts_mod.init_train_state(model, cfg)
    return graphdef, state


def fresh(state):
    return jax.tree.map(jnp.copy, state)


@pytest.fixture(scope="module")
def forward(init):
    graphdef, _ = init
    return jax.jit(lambda params, rest, *a: nnx.merge(graphdef, params, rest)(*a))


def obs_args(batch):
    return [batch[k] for k in ("rgb", "points", "valid", "proprio", "lang_ids", "lang_mask")]


@pytest.fixture(scope="module")
def trained(cfg, batch, teacher, init):
    """Builds the multi-step train step once, runs 3 calls (trace count) then more (overfit)."""
    graphdef, state0 = init
    state = fresh(state0)
    step = ts_mod.make_train_step(graphdef, cfg, teacher)
    key = jax.random.key(0)
    first, states = [], []
    for _ in range(3):
        state, m = step(state, batch, key)
        first.append(jax.device_get(m))
        states.append(fresh(state.params) if not states else None)
    traces_after_3 = step.trace_count()
    for _ in range(OVERFIT_STEPS - 3):
        state, m = step(state, batch, key)
    return dict(graphdef=graphdef, state=state, first=first, last=jax.device_get(m), traces=traces_after_3,
                step=step, params_after_1=states[0])


# ------------------------------------------------------------------------------------------------ language
def test_tokenizer_vocab_encode_decode(tok):
    assert tok.vocab[0] == language.PAD
    words = {w for s in SENTENCES for w in s.split()}
    assert tok.vocab_size == len(words) + 1
    ids, mask = tok.encode("Close the RED jar")
    assert ids.shape == (8,) and ids.dtype == np.int32 and mask.tolist() == [True] * 4 + [False] * 4
    assert tok.decode(ids, mask) == "close the red jar"
    assert language.Tokenizer.from_dict(tok.to_dict()).vocab == tok.vocab
    with pytest.raises(language.UnknownWordError, match=r"'blue'.*vocabulary has %d" % tok.vocab_size):
        tok.encode("close the blue jar")
    with pytest.raises(ValueError, match="max_len"):
        tok.encode(" ".join(["the"] * 9))


def test_precomputed_text_features(tok, tmp_path):
    rng = np.random.default_rng(0)
    feats = {s: rng.normal(size=(len(s.split()) + 2, 5)).astype(np.float32) for s in SENTENCES}
    path = tmp_path / "text.npz"
    np.savez(path, **feats)
    table = language.load_text_features(path, tok)
    assert table.feats.shape == (4, 8, 5) and table.mask[0].sum() == len(SENTENCES[0].split()) + 2
    mod = language.PrecomputedTextFeatures(table, 12, rngs=nnx.Rngs(0))
    ids, mask = tok.encode_batch([SENTENCES[2], SENTENCES[0]])
    x, m = mod(jnp.asarray(ids), jnp.asarray(mask))
    assert x.shape == (2, 8, 12)
    np.testing.assert_array_equal(np.asarray(m), table.mask[[2, 0]])
    want = np.asarray(mod.proj(jnp.asarray(table.feats[2])))
    np.testing.assert_allclose(np.asarray(x[0]), want, rtol=1e-5, atol=1e-5)
    np.savez(tmp_path / "missing.npz", **{SENTENCES[0]: feats[SENTENCES[0]]})
    with pytest.raises(KeyError, match="no features"):
        language.load_text_features(tmp_path / "missing.npz", tok)


# ------------------------------------------------------------------------------------------------ config
def test_config_validation_and_roundtrip(cfg):
    assert config_lib.from_dict(PolicyConfig, config_lib.to_dict(cfg)) == cfg
    assert (cfg.grid, cfg.num_tokens, cfg.token_dim, cfg.rot_bins) == (4, 64, 32, 72)
    paper = policy_model("paper")
    assert (paper.num_tokens, paper.seq_len, paper.num_latents, paper.latent_dim) == (8000, 8077, 2048, 512)
    assert policy_model("default").num_tokens == 1728
    with pytest.raises(ValueError, match="divisible"):
        policy_model("test", D=18)
    with pytest.raises(ValueError, match="distill"):
        policy_model("test", distill="two_step")
    with pytest.raises(KeyError, match="nope"):
        cfg.replace(nope=1)


# ------------------------------------------------------------------------------------------------ parts
def _shape(x):
    return jax.tree.map(lambda a: tuple(a.shape), x)


def test_part_shapes(cfg, batch):
    """Shapes of every part (abstract evaluation: nothing is initialised or compiled)."""
    rb = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch.items()}

    def parts():
        rngs = nnx.Rngs(1)
        vox = VoxelEncoder(cfg.D, cfg.patch, cfg.bounds_array, cfg.voxel_dim, rngs=rngs)
        lang = language.LearnedLanguageEncoder(cfg.vocab_size, cfg.max_lang_len, cfg.token_dim, rngs=rngs)
        enc = ObservationEncoder(vox, lang, grid=4, voxel_dim=cfg.voxel_dim, proprio_dim=4, lang_len=8, rngs=rngs)
        e = enc(*[batch[k] for k in ("rgb", "points", "valid", "proprio", "lang_ids", "lang_mask")])
        per = PerceiverIO(cfg.token_dim, 32, 64, 2, 2, 32, 1, 32, 4, rngs=rngs)
        out, lat = per(e["seq"], e["seq_mask"])
        grid = out[:, 8:].reshape(B, 4, 4, 4, cfg.token_dim)
        heads = {m: TranslationHead(cfg.token_dim, cfg.voxel_dim, 8, 4, m, rngs=rngs)(grid, e["d0"])
                 for m in ("peract", "transpose")}
        mlp = ActionMLP(40, 16, 8, 220, rngs=rngs)(jnp.ones((B, 40)))
        vm = VoxelEncoder(cfg.D, cfg.patch, cfg.bounds_array, cfg.voxel_dim, moments=True, rngs=rngs)
        moments = (vm.pre.kernel.value, *vm(batch["rgb"], batch["points"], batch["valid"]))
        return e, out, lat, heads, mlp, moments

    del rb
    e, out, lat, heads, mlp, moments = jax.eval_shape(parts)
    # PolicyConfig.voxel_moments: 6 more input channels (the points' in-voxel spread), the same d0 and tokens
    assert moments[0].shape == (1, 1, 1, 16, cfg.voxel_dim) and moments[1].shape == e["d0"].shape
    Cv, C = cfg.voxel_dim, cfg.token_dim
    assert e["d0"].shape == (B, 16, 16, 16, Cv)
    assert e["x_t"].shape == (B, 64, C) and e["seq"].shape == (B, 72, C) and e["seq_mask"].shape == (B, 72)
    assert out.shape == (B, 72, C) and lat.shape == (B, 32, 64)
    for logits, u in heads.values():
        assert logits.shape == (B, 16, 16, 16) and logits.dtype == jnp.float32 and u.shape == (B, 16, 16, 16, Cv)
    assert mlp.shape == (B, 220)
    # spatial softmax: one hot cell at (x=0, y=4, z=2) of a 5^3 grid -> its [-1, 1] coordinates
    v = jnp.zeros((1, 5, 5, 5, 1)).at[0, 0, 4, 2, 0].set(1.0)
    np.testing.assert_allclose(np.asarray(spatial_softmax_3d(v, 0.001))[0], [-1.0, 1.0, 0.0], atol=1e-4)


def test_model_outputs_masking_and_bf16(cfg, batch, init, forward):
    graphdef, state = init
    out = forward(state.params, state.rest, *obs_args(batch))
    assert out.trans.shape == (B, 16, 16, 16) and out.rot.shape == (B, 3, 72)
    assert out.grip.shape == (B, 2) and out.coll.shape == (B, 2) and out.l2 is None
    assert out.x_t.shape == out.x_next.shape == (B, 64, cfg.token_dim)
    assert out.z_t.shape == out.z_next.shape == (B, 64, 128)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(out))
    # a padding token (mask False) cannot change anything: swap its id
    ids = batch["lang_ids"].at[:, 7].set(3)
    out2 = forward(state.params, state.rest, *obs_args(dict(batch, lang_ids=ids)))
    np.testing.assert_array_equal(np.asarray(out2.x_next), np.asarray(out.x_next))
    # ... while a real token does
    out3 = forward(state.params, state.rest, *obs_args(dict(batch, lang_ids=batch["lang_ids"].at[:, 0].set(3))))
    assert float(jnp.max(jnp.abs(out3.x_next - out.x_next))) > 1e-3
    # bfloat16 matmuls: the same parameters (float32) under a bf16 graph; logits stay float32 and close
    gd16 = nnx.split(nnx.eval_shape(lambda: PolicyModel(cfg.replace(dtype="bfloat16"), rngs=nnx.Rngs(0))))[0]
    out16 = jax.jit(lambda p, r, *a: nnx.merge(gd16, p, r)(*a))(state.params, state.rest, *obs_args(batch))
    assert out16.trans.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(out16.trans)))
    corr = np.corrcoef(np.asarray(out16.trans).ravel(), np.asarray(out.trans).ravel())[0, 1]
    assert corr > 0.98
    # L2 head variant: shapes only
    l2 = jax.eval_shape(lambda: PolicyModel(cfg.replace(action_head="l2", distill="none"), rngs=nnx.Rngs(0))(
        *obs_args(batch)))
    assert l2.trans is None and l2.l2.shape == (B, 9) and l2.z_t is None
    with pytest.raises(ValueError, match="proprio"):
        forward(state.params, state.rest, *obs_args(batch)[:3], jnp.zeros((B, 3)), *obs_args(batch)[4:])


# ------------------------------------------------------------------------------------------------ distillation
def test_distill_terms_values_and_lambda():
    x = jax.random.normal(jax.random.key(0), (2, 10, 8))
    same = distill.distill_terms(x, x, x, x)
    opp = distill.distill_terms(x, -x, x, -x)
    np.testing.assert_allclose([float(same["distill_t"]), float(same["distill_next"])], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose([float(opp["distill_t"]), float(opp["distill_next"])], [2.0, 2.0], atol=1e-6)
    assert float(distill.distill_terms(x, 3.0 * x)["distill"]) == pytest.approx(0.0, abs=1e-6)  # scale-free
    single = distill.distill_terms(x, -x)
    assert float(single["distill_next"]) == 0.0 and float(single["distill"]) == pytest.approx(2.0)
    # 6 values over 1200 steps: a new value every 200 steps; past the end the last value stays
    lam = [float(distill.distill_lambda(s, 1200)) for s in (0, 199, 200, 599, 600, 1199, 5000)]
    np.testing.assert_allclose(lam, [1.0, 1.0, 0.5, 0.3, 0.2, 0.05, 0.05])


def test_teacher_gradient_is_exactly_zero(cfg, batch, teacher, init):
    graphdef, state = init
    t_gd, t_state = teacher
    loss = functools.partial(ts_mod.compute_loss, graphdef=graphdef, teacher_graphdef=t_gd, cfg=cfg)
    g_fn = jax.jit(jax.grad(lambda p, t: loss(p, state.rest, t, batch, jax.random.key(1), jnp.int32(0))[0],
                            argnums=(0, 1)))
    g_pol, g_teach = g_fn(state.params, t_state)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g_pol))
    assert float(optax_norm(g_pol)) > 0
    t_leaves = jax.tree.leaves(g_teach)
    assert t_leaves and all(float(jnp.max(jnp.abs(x))) == 0.0 for x in t_leaves)


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


# ------------------------------------------------------------------------------------------------ train step
def test_train_step_compiles_once_and_overfits(trained, cfg, batch, init):
    assert trained["traces"] == 1
    assert trained["step"].trace_count() == 1  # still one after all the calls
    m0 = trained["first"][0]
    for k in ("loss", "loss_trans", "loss_rot", "loss_grip", "loss_coll", "distill_t", "distill_next", "distill",
              "distill_lambda", "acc_trans", "acc_trans_1vox", "acc_rot", "acc_grip", "acc_coll", "grad_norm",
              "param_norm", "update_norm", "lr", "aug_ok"):
        assert np.isfinite(m0[k]), k
    assert m0["distill_lambda"] == 1.0 and m0["grad_norm"] > 0 and 0 < m0["distill_t"] < 2
    # every policy parameter got a nonzero gradient in step 1 (weight decay 0: Adam moves it iff grad != 0), except
    # embeddings of words not in the batch and positional encodings of padding positions (masked out)
    moved = {k: np.asarray(a[...]) != np.asarray(b[...])
             for (k, a), (_, b) in zip(nnx.to_flat_state(init[1].params), nnx.to_flat_state(trained["params_after_1"]))}
    used_words = np.unique(np.asarray(batch["lang_ids"])[np.asarray(batch["lang_mask"])])
    used_pos = np.asarray(batch["lang_mask"]).any(0)
    assert moved.pop(("encoder", "language", "embed", "embedding"))[used_words].all()
    assert moved.pop(("encoder", "language", "pos"))[used_pos].all()
    seq_pos = moved.pop(("encoder", "pos"))
    assert seq_pos[8:].all() and seq_pos[:8][used_pos].all() and not seq_pos[:8][~used_pos].any()
    unmoved = [k for k, v in moved.items() if not v.all()]
    assert not unmoved, unmoved
    last = trained["last"]
    assert last["loss"] < 0.5 * m0["loss"]
    assert float(last["distill_lambda"]) == pytest.approx(0.05)  # last step of total_steps -> the 6th value
    # deterministic check after training: argmax translation == label voxel, rotation bins within +-1
    act = agent_core.make_act_fn(trained["graphdef"], cfg)
    obs = {k: batch[k] for k in agent_core.OBS_KEYS}
    pos, quat, grip, coll = act((trained["state"].params, trained["state"].rest), obs)
    assert pos.shape == (B, 3) and quat.shape == (B, 4) and grip.shape == coll.shape == (B,)
    want = lab.encode_action(batch["action_pos"], batch["action_quat"], batch["action_grip"], batch["action_coll"],
                             cfg.bounds_array, cfg.D)
    got = lab.encode_action(pos, quat, grip, coll, cfg.bounds_array, cfg.D)
    np.testing.assert_array_equal(np.asarray(got.trans_idx), np.asarray(want.trans_idx))
    assert np.all(np.asarray(lab.rot_bin_distance(got.rot_bins, want.rot_bins, 72)) <= 1)
    np.testing.assert_array_equal(np.asarray(grip), np.asarray(batch["action_grip"]).astype(bool))
    np.testing.assert_array_equal(np.asarray(coll), np.asarray(batch["action_coll"]).astype(bool))


def test_step_with_augmentation_vmaps_over_seeds(cfg, batch, teacher, init):
    """Augmentation on, a seed axis (two train states, two keys) through the step: traced abstractly (compiling a
    seed-vmapped step on CPU costs a minute; the augmentation's numbers are tested in test_labels.py)."""
    graphdef, state = init
    states = jax.tree.map(lambda a: jax.ShapeDtypeStruct((2,) + a.shape, a.dtype), state)
    step = ts_mod.make_train_step(graphdef, cfg.replace(augment=True), teacher)
    keys = jax.random.split(jax.random.key(5), 2)
    new, m = jax.eval_shape(jax.vmap(step.pure, in_axes=(0, None, 0, None)), states, batch, keys, teacher[1])
    assert m["loss"].shape == (2,) and m["aug_ok"].shape == (2,) and new.step.shape == (2,)
    assert jax.tree.structure(new) == jax.tree.structure(states)


def test_pretrain_finetune_trains_the_extractor(tok, batch):
    cfg = policy_model("test", vocab_size=tok.vocab_size, distill="pretrain_finetune", action_head="l2")
    with pytest.raises(ValueError, match="extractor"):
        PolicyModel(cfg, rngs=nnx.Rngs(0))
    ext = StandInExtractor(cfg.D, cfg.bounds, rngs=nnx.Rngs(2))
    model = PolicyModel(cfg, rngs=nnx.Rngs(0), extractor=ext)
    graphdef, state = ts_mod.init_train_state(model, cfg)
    with pytest.raises(ValueError, match="teacher"):
        ts_mod.make_train_step(graphdef, cfg, (graphdef, state.params))
    loss = functools.partial(ts_mod.compute_loss, graphdef=graphdef, teacher_graphdef=None, cfg=cfg)
    g = jax.jit(jax.grad(lambda p: loss(p, state.rest, None, batch, jax.random.key(0), jnp.int32(0))[0]))(
        state.params)
    g_ext = g["encoder"]["volume"]["extractor"]
    assert jax.tree.leaves(g_ext) and all(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree.leaves(g_ext))


def test_teacher_checks_and_batch_validation(cfg, batch, tok):
    class T:
        D, bounds = 16, cfg.bounds
    ts_mod.check_teacher_config(T, cfg)
    T.D = 32
    with pytest.raises(ValueError, match="D=32"):
        ts_mod.check_teacher_config(T, cfg)
    nb = {k: np.asarray(v) for k, v in batch.items()}
    ts_mod.validate_batch(nb, cfg)
    with pytest.raises(KeyError, match="next_points"):
        ts_mod.validate_batch({k: v for k, v in nb.items() if k != "next_points"}, cfg)
    bad = dict(nb, points=nb["points"].copy())
    bad["points"][1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match=r"points.*NaN.*\[1, 2, 3, 0\]"):
        ts_mod.validate_batch(bad, cfg)
    with pytest.raises(ValueError, match="lang_ids"):
        ts_mod.validate_batch(dict(nb, lang_ids=nb["lang_ids"].astype(np.float32)), cfg)


def test_token_convs_and_trans_context_are_equivariant_and_widen_the_heads_reach():
    """``token_convs`` residual k3 blocks on the token grid: shifting the scene by one token shifts the logits by p
    voxels, and a token 2 tokens away from an object sees it only through them (the 'transpose' head alone reaches
    +-2 voxels, less than one patch of 4)."""
    C, Cv, p, g = 8, 4, 4, 10  # the object stays >= 3 tokens from the borders (zero padding)
    D = g * p
    rng = np.random.default_rng(0)
    blob = rng.normal(size=(2, 2, 2, C)).astype(np.float32)
    blob_d0 = rng.normal(size=(2 * p, 2 * p, 2 * p, Cv)).astype(np.float32)

    def scene(t):  # the object occupies tokens t..t+1 on every axis (and their voxels in d0); zero elsewhere
        x = np.zeros((1, g, g, g, C), np.float32)
        x[0, t:t + 2, t:t + 2, t:t + 2] = blob
        d0 = np.zeros((1, D, D, D, Cv), np.float32)
        v = t * p
        d0[0, v:v + 2 * p, v:v + 2 * p, v:v + 2 * p] = blob_d0
        return jnp.asarray(x), jnp.asarray(d0)

    heads = {n: TranslationHead(C, Cv, 8, p, "transpose", token_convs=n, rngs=nnx.Rngs(3)) for n in (0, 2)}
    for n, head in heads.items():
        a, _ = head(*scene(3))
        b, _ = head(*scene(4))
        np.testing.assert_allclose(np.asarray(b)[0, p:, p:, p:], np.asarray(a)[0, :-p, :-p, :-p], atol=1e-5,
                                   err_msg=f"token_convs={n}")
    # the voxels of token (6, 6, 6): two tokens past the object's far corner (tokens 3..4 in scene(3))
    far = (0, slice(6 * p, 7 * p), slice(6 * p, 7 * p), slice(6 * p, 7 * p))
    empty = (jnp.zeros((1, g, g, g, C)), jnp.zeros((1, D, D, D, Cv)))
    for n, head in heads.items():
        diff = np.abs(np.asarray(head(*scene(3))[0])[far] - np.asarray(head(*empty)[0])[far]).max()
        assert (diff > 1e-4) if n == 2 else (diff == 0.0), (n, diff)
    # trans_context: dilated (1, 2, 4) residual convs on u reach +-2 + 7 voxels past the object's voxels (12..19)
    for n, reach in ((0, False), (3, True)):
        head = TranslationHead(C, Cv, 8, p, "transpose", context=n, rngs=nnx.Rngs(4))
        at = (0, 27, 27, 27)  # 8 voxels past the object's far corner
        diff = abs(float(head(*scene(3))[0][at]) - float(head(*empty)[0][at]))
        assert (diff > 0.0) == reach, (n, diff)
    # the head's conv paths (PolicyConfig.conv_impl) compute one function: same parameters, same logits and u
    outs = {impl: TranslationHead(C, Cv, 8, p, "transpose", context=3, conv_impl=impl, rngs=nnx.Rngs(4))(*scene(3))
            for impl in ("shift", "lax", "s2b")}
    for impl in ("lax", "s2b"):
        for a, b in zip(outs[impl], outs["shift"]):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4, err_msg=impl)
    with pytest.raises(ValueError, match="token_convs must be an int >= 0, got -1"):
        TranslationHead(C, Cv, 8, p, "transpose", token_convs=-1, rngs=nnx.Rngs(0))


def test_lang_film_lets_the_head_pick_the_object_the_instruction_names():
    """Two objects, the instruction names one, the token grid says nothing: without FiLM the head's logits cannot
    depend on the instruction (so it is right for at most one of the two); with FiLM it learns to pick either."""
    import optax

    C, Cv, p, g = 8, 4, 2, 4
    D = g * p
    rng = np.random.default_rng(1)
    d0 = np.zeros((2, D, D, D, Cv), np.float32)
    obj_a, obj_b = (1, 2, 1), (6, 5, 2)
    for i in range(2):  # the same scene twice; only the instruction differs
        d0[i][obj_a] = [1.0, 0.0, 0.5, 0.0]
        d0[i][obj_b] = [0.0, 1.0, 0.5, 0.0]
    d0 = jnp.asarray(d0)
    x_grid = jnp.zeros((2, g, g, g, C))
    lang = jnp.asarray(rng.normal(size=(2, C)).astype(np.float32))
    target = jnp.asarray([np.ravel_multi_index(obj_a, (D,) * 3), np.ravel_multi_index(obj_b, (D,) * 3)])

    plain = TranslationHead(C, Cv, 8, p, "transpose", rngs=nnx.Rngs(0))
    logits, _ = plain(x_grid, d0)
    np.testing.assert_array_equal(np.asarray(logits[0]), np.asarray(logits[1]))  # blind to the instruction

    head = TranslationHead(C, Cv, 8, p, "transpose", lang_dim=C, rngs=nnx.Rngs(0))
    np.testing.assert_allclose(np.asarray(head(x_grid, d0, lang)[0]), np.asarray(logits), atol=1e-6)  # FiLM = 1 at init
    opt = nnx.Optimizer(head, optax.adam(3e-2), wrt=nnx.Param)

    @nnx.jit
    def step(head, opt):
        def loss(h):
            lg = h(x_grid, d0, lang)[0].reshape(2, -1)
            return optax.softmax_cross_entropy_with_integer_labels(lg, target).mean()
        l, grads = nnx.value_and_grad(loss)(head)
        opt.update(head, grads)
        return l

    for _ in range(150):
        step(head, opt)
    pred = np.asarray(jnp.argmax(head(x_grid, d0, lang)[0].reshape(2, -1), -1))
    np.testing.assert_array_equal(pred, np.asarray(target))
    with pytest.raises(ValueError, match="needs lang"):
        head(x_grid, d0)


def test_local_translation_head_reads_d0_and_the_film_vector_only(cfg, batch):
    """``trans_tokens=False``: the head's logits do not change with the token grid but do with d0; a policy built
    so (with ``film_proprio``) runs, and its translation depends on the proprio through FiLM once FiLM is non-zero;
    the combinations that leave the head without the instruction are refused with the field's name."""
    C, Cv, p, g = 8, 4, 2, 4
    D = g * p
    rng = np.random.default_rng(2)
    head = TranslationHead(C, Cv, 8, p, "transpose", lang_dim=C + 4, context=1, tokens=False, rngs=nnx.Rngs(0))
    d0 = jnp.asarray(rng.normal(size=(1, D, D, D, Cv)).astype(np.float32))
    film = jnp.asarray(rng.normal(size=(1, C + 4)).astype(np.float32))
    a, u = head(jnp.zeros((1, g, g, g, C)), d0, film)
    b, _ = head(jnp.asarray(rng.normal(size=(1, g, g, g, C)).astype(np.float32)), d0, film)
    assert a.shape == (1, D, D, D) and u.shape == (1, D, D, D, Cv)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    c, _ = head(jnp.zeros((1, g, g, g, C)), d0 * 2.0, film)
    assert np.abs(np.asarray(c) - np.asarray(a)).max() > 1e-4
    with pytest.raises(ValueError, match="needs lang_dim > 0"):
        TranslationHead(C, Cv, 8, p, "transpose", tokens=False, rngs=nnx.Rngs(0))

    local = dataclasses.replace(cfg, lang_film=True, film_proprio=True, trans_tokens=False)
    model = PolicyModel(local, rngs=nnx.Rngs(0))
    assert model.trans_head.film.in_features == cfg.token_dim + cfg.proprio_dim
    head_w = model.trans_head.film.kernel
    head_w[...] = jnp.asarray(rng.normal(scale=0.5, size=head_w[...].shape).astype(np.float32))
    trans = nnx.jit(lambda m, *a: m(*a).trans)  # one compile for both calls (eager op-by-op is slower on CPU)
    args = obs_args(batch)
    out = trans(model, *args)
    assert out.shape == (args[0].shape[0],) + (cfg.D,) * 3 and np.isfinite(np.asarray(out)).all()
    args[3] = args[3].at[:, -1].add(0.5)  # another keyframe time
    assert np.abs(np.asarray(trans(model, *args)) - np.asarray(out)).max() > 1e-4
    for kw, name in ((dict(trans_tokens=False), "trans_tokens"), (dict(film_proprio=True), "film_proprio"),
                     (dict(lang_film=True, trans_tokens=False, token_convs=1), "token_convs")):
        with pytest.raises(ValueError, match=f"PolicyConfig.{name}"):
            dataclasses.replace(cfg, **kw)


def test_voxel_distillation_reaches_the_local_head(cfg, batch, teacher):
    """``distill_voxels``: the loss gains lambda * w * mean_voxels(1 - cos(conv1x1(u), F)), computed from the teacher's
    full-resolution F (checked against a direct computation), and its gradient reaches the local translation head's
    convolutions, which the token distillation does not touch; cached teacher tokens are refused, and without a
    teacher the weight is inactive (no projection built, the loss of weight 0)."""
    from gem3d_jax.policy.distill import cosine_distance, distill_lambda

    # action weights 0: the loss is lambda * (L_distill + w L_vox), and the head's final conv (read by the logits
    # and by z_vox only) gets its gradient from L_vox alone
    vcfg = dataclasses.replace(cfg, distill="single_step", lang_film=True, film_proprio=True, trans_tokens=False,
                               trans_context=1, distill_voxels=2.0, trans_weight=0.0, rot_weight=0.0,
                               grip_weight=0.0, coll_weight=0.0)
    model = PolicyModel(vcfg, rngs=nnx.Rngs(0))
    graphdef, state = ts_mod.init_train_state(model, vcfg)
    t_gd, t_state = teacher
    loss = functools.partial(ts_mod.compute_loss, graphdef=graphdef, teacher_graphdef=t_gd, cfg=vcfg)
    step = jnp.int32(0)

    @jax.jit
    def run(params):
        def f(p):
            total, (m, _) = loss(p, state.rest, t_state, batch, jax.random.key(1), step)
            return total, m
        (total, m), g = jax.value_and_grad(f, has_aux=True)(params)
        out = nnx.merge(graphdef, params, state.rest)(*obs_args(batch))
        F, _ = nnx.merge(t_gd, t_state)(batch["rgb"], batch["points"], batch["valid"])
        return total, m, g, jnp.mean(cosine_distance(out.z_vox, F)), out.z_vox.shape, F.shape

    total, m, g, direct, zs, fs = run(state.params)
    assert tuple(zs) == tuple(fs) == (batch["rgb"].shape[0],) + (cfg.D,) * 3 + (cfg.teacher_dim,)
    assert float(m["distill_vox"]) == pytest.approx(float(direct), rel=1e-4) and 0.0 < float(direct) < 2.0
    lam = float(distill_lambda(0, vcfg.total_steps, vcfg.lambda_schedule))
    assert float(total) == pytest.approx(lam * (float(m["distill"]) + 2.0 * float(direct)), rel=1e-4)
    assert float(jnp.abs(g["trans_head"]["final"]["kernel"][...]).max()) > 0
    assert float(jnp.abs(g["voxel_proj"]["kernel"][...]).max()) > 0
    cached = dict(batch, teacher_tokens=jnp.zeros((batch["rgb"].shape[0], cfg.grid ** 3, cfg.teacher_dim)))
    with pytest.raises(ValueError, match="distill_voxels"):
        loss(state.params, state.rest, t_state, cached, jax.random.key(1), step)
    with pytest.raises(ValueError, match="PolicyConfig.distill_voxels"):
        dataclasses.replace(vcfg, action_head="l2")
    # PerAct from a preset that sets the weight for GEM3D: the term is off, stored as 0, and no parameter is added
    for w in (0.0, 1.0):
        pcfg = dataclasses.replace(vcfg, distill="none", distill_voxels=w)
        assert pcfg.distill_voxels == 0.0
        pm = PolicyModel(pcfg, rngs=nnx.Rngs(0))
        assert pm.voxel_proj is None
        p_gd, p_state = ts_mod.init_train_state(pm, pcfg)
        total_w, (m_w, _) = ts_mod.compute_loss(p_state.params, p_state.rest, None, batch, jax.random.key(1), step,
                                                graphdef=p_gd, teacher_graphdef=None, cfg=pcfg)
        assert float(m_w["distill_vox"]) == 0.0
        if w == 0.0:
            base = float(total_w)
    assert float(total_w) == base


def test_time_features_separate_consecutive_keyframes(cfg):
    """``time_features`` n: the proprio gains sin / cos of pi 2^j t, so keyframes k and k + 1 (0.083 apart in PerAct's
    t) lie far apart in the new pairs; n = 0 is PerAct's proprio unchanged; the encoder and the FiLM vector widen."""
    from gem3d_jax.policy.data import time_feature

    p = np.zeros((2, 4), np.float32)
    p[:, -1] = time_feature(np.array([0, 1]), 25)
    np.testing.assert_array_equal(np.asarray(proprio_features(jnp.asarray(p), 0)), p)
    f = np.asarray(proprio_features(jnp.asarray(p), 4))
    assert f.shape == (2, 12)
    np.testing.assert_array_equal(f[:, :4], p)
    np.testing.assert_allclose(f[:, 4:8], np.sin(np.pi * 2.0 ** np.arange(4) * p[:, -1:]), atol=1e-6)
    np.testing.assert_allclose(f[:, 8:], np.cos(np.pi * 2.0 ** np.arange(4) * p[:, -1:]), atol=1e-6)
    assert abs(p[1, -1] - p[0, -1]) < 0.1 and np.abs(f[1] - f[0]).max() > 0.8
    tcfg = dataclasses.replace(cfg, time_features=3, lang_film=True, film_proprio=True, trans_tokens=False)
    model = PolicyModel(tcfg, rngs=nnx.Rngs(0))
    assert model.encoder.proprio.in_features == cfg.proprio_dim + 6
    assert model.trans_head.film.in_features == cfg.token_dim + cfg.proprio_dim + 6
    with pytest.raises(ValueError, match="time_features"):
        dataclasses.replace(cfg, time_features=-1)


def test_action_final_dim_widens_only_the_action_mlp(cfg):
    """``action_final_dim`` > 0: the rotation / gripper / collision MLP's last hidden layer gets its own width; the
    translation volume keeps ``final_dim``; 0 is PerAct's one shared width."""
    base = PolicyModel(cfg, rngs=nnx.Rngs(0))
    assert base.mlp.fc1.out_features == cfg.final_dim
    wide = PolicyModel(dataclasses.replace(cfg, action_final_dim=3 * cfg.final_dim), rngs=nnx.Rngs(0))
    assert wide.mlp.fc1.out_features == wide.mlp.out.in_features == 3 * cfg.final_dim
    assert wide.mlp.out.out_features == 3 * cfg.rot_bins + 4
    shapes = lambda m: jax.tree.map(jnp.shape, nnx.state(m.trans_head, nnx.Param))
    assert shapes(wide) == shapes(base)  # the translation head is unchanged
    with pytest.raises(ValueError, match="action_final_dim"):
        dataclasses.replace(cfg, action_final_dim=-1)


def test_rot_crop_reads_d0_around_the_target_voxel(cfg, batch):
    """PolicyConfig.rot_crop = r: the MLP's extra input is d0's (2r+1)^3 block centred on the target voxel (zeros past
    the grid's faces), flattened; at training the label voxel (teacher forcing), at inference the heatmap's arg-max;
    the rotation it predicts depends on which voxel that is."""
    c = cfg.replace(rot_crop=1, distill="none")
    model = PolicyModel(c, rngs=nnx.Rngs(0))
    D, Cv = c.D, c.voxel_dim
    d0 = jax.random.normal(jax.random.key(3), (2, D, D, D, Cv))
    idx = jnp.asarray([[5, 6, 7], [0, D - 1, 3]], jnp.int32)  # inside; on two faces
    got = np.asarray(model._crop_features(idx, d0)).reshape(2, 3, 3, 3, Cv)
    ref = np.zeros((2, 3, 3, 3, Cv), np.float32)
    dn = np.asarray(d0)
    for b in range(2):
        for a, i in enumerate(range(-1, 2)):
            for e, j in enumerate(range(-1, 2)):
                for f, k in enumerate(range(-1, 2)):
                    p = np.asarray(idx[b]) + (i, j, k)
                    if np.all((p >= 0) & (p < D)):
                        ref[b, a, e, f] = dn[b, p[0], p[1], p[2]]
    np.testing.assert_allclose(got, ref, atol=1e-6)
    out = model(*obs_args(batch))  # arg-max target
    assert out.rot.shape == (B, 3, 72) and np.all(np.isfinite(np.asarray(out.rot)))
    far = jnp.zeros((B, 3), jnp.int32)  # a corner voxel, away from the scene's points
    forced = model(*obs_args(batch), trans_idx=far)
    assert float(jnp.max(jnp.abs(forced.rot - out.rot))) > 1e-5
    np.testing.assert_array_equal(np.asarray(forced.trans), np.asarray(out.trans))  # the heatmap does not read it
    with pytest.raises(Exception, match="rot_crop"):
        cfg.replace(rot_crop=-1)
