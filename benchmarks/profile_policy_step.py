"""Where the time of one GEM3D policy train step goes (``gem3d_jax.policy.train_step``), preset ``paper`` by default.

Sizes come from ``experiments/configs.py``: ``policy_preset(preset).policy`` (paper: D = 100, patch 5 -> 8,000 tokens
+ 77 language tokens, 2,048 latents x 512, depth 6, PerAct upsampling, multi-step distillation) and, as the frozen
teacher, ``Extractor3D(pretrain_preset(preset).model.extractor)`` (randomly initialised: its weights do not change
its cost). Inputs are random but valid (``bench_scaling._policy_batch``): a 128x128 front view for o_t and o_{t+1},
points uniform inside the workspace bounds (80 % valid), random language ids, proprio and target action.

The step (``make_train_step`` -> ``compute_loss``) is cut into the pieces below. Each is jitted on its own
(sub-modules taken out of the model with ``nnx.split`` and put back with ``nnx.merge`` inside the jitted function)
and run on the real intermediate arrays of the chain (each stage's input is the output of the stage before, with
the step's own keys, so the chained loss equals ``compute_loss``'s; the difference is printed). "fwd+bwd" is
``jax.vjp`` of the stage w.r.t. its parameters and its differentiable inputs, with a random cotangent of the
output's shape (the gradient flowing into the stage in the real step has that shape):

  augmentation + labels    SE(3) augmentation of o_t / o_{t+1} points and the target, PerAct labels   (no grad)
  encoder                  voxelisation (10-channel D^3 occupancy, no grad) + conv 1x1 + patchify conv + proprio +
                           language + positions -> (d0, x_t, sequence);  sub-row: voxelisation alone
  PerceiverIO              cross-attention in, depth x self-attention, decoder cross-attention (with dropout)
  translation head         upsampling of the token grid to D^3 + the two full-resolution 3x3x3 convs -> logits
                           sub-rows: upsampling, full-res convs (run on the same arrays)
  pooled features + MLP    spatial softmax + max-pool of d0, x_{t+1}, u, then the rotation/gripper/collision MLP
  teacher forward          the frozen extractor on o_t and o_{t+1} (batch 2B) + patchify to tokens (no grad)
                           sub-rows: 2D CNN, crop + FPS, occupancy + feature volumes, 3D U-Net, tokens
  losses                   CE over D^3 / rot / grip / coll, distillation projection + cosine terms
  optimizer update         AdamW on the raveled parameters + the step's gradient / parameter norms (as
                           ``make_train_step``; the parameters stand in for the gradients)

and the references measured as one program: ``compute_loss`` forward (everything but the backward and the
optimizer) and the whole jitted train step (``step.jitted``, donated state), also with ``distill='none'`` (no
teacher, PerAct) and with ``dtype='bfloat16'`` (matmuls / convs in bf16). "backward (derived)" = whole step -
forward - optimizer. The sums of the stages sit next to the references (the gap is what XLA gains by fusing or
scheduling across stages, or loses to dispatch and memory round-trips). Batch 1 (the paper's) gets every row,
larger batches (``--batches``) the main rows only and only while the time budget lasts.

Times: median of up to ``--reps`` calls (fewer for slow ones, at most ``--max-s`` s per measurement), each to
``jax.block_until_ready``, after warm-up. All programs of a batch size are compiled in parallel threads
(``--compile-workers``; XLA releases the GIL) before anything is timed; compile seconds are in the full table.

GPU machine (H100; ~3-4 min, most of it compiling the 20-30 programs per batch size):
    python -m benchmarks.profile_policy_step --out benchmarks/logs/profile_policy_paper_h100.md --trace /tmp/policy_trace
(``--trace`` adds the device kernels of one whole step, summed from the profiler's trace, to the --out file.)
CPU smoke test of the script (tiny preset, < 60 s):
    python -m benchmarks.profile_policy_step --quick --out /tmp/profile_policy_quick.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from benchmarks._timing import T0, compile_all, log, measure  # noqa: E402

# (key, label, detail row (first batch size only, not in the sums), has a backward)
ROWS = [
    ("augment", "augmentation + labels", False, False),
    ("encoder", "encoder (voxelisation + convs + language + positions)", False, True),
    ("voxelise", "  └ voxelisation alone", True, False),
    ("perceiver", "PerceiverIO", False, True),
    ("head", "translation head", False, True),
    ("upsample", "  └ upsampling (token grid -> D^3)", True, True),
    ("fullres", "  └ full-res convs (concat d0, 3x3x3 -> C_v, 3x3x3 -> 1)", True, True),
    ("mlp", "pooled features + action MLP", False, True),
    ("pooled", "  └ pooled features alone", True, True),
    ("teacher", "teacher forward (o_t and o_t+1, batch 2B) + tokens", False, False),
    ("t_cnn", "  └ teacher 2D CNN", True, False),
    ("t_sample", "  └ teacher crop + FPS", True, False),
    ("t_volumes", "  └ teacher occupancy + feature volumes", True, False),
    ("t_unet", "  └ teacher 3D U-Net", True, False),
    ("t_tokens", "  └ teacher patchify tokens", True, False),
    ("loss", "losses (CE, distill projection, cosine)", False, True),
    ("optimizer", "optimizer update (AdamW, raveled)", False, False),
]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="markdown file for the full table")
    p.add_argument("--quick", action="store_true", help="tiny preset on CPU (smoke test of the script)")
    p.add_argument("--preset", default=None, help="tiny | default | paper (default paper; --quick: tiny)")
    p.add_argument("--batches", default=None, help="batch sizes, comma separated (default 1,4; --quick: 1)")
    p.add_argument("--variants", default=None, help="extra whole steps at the first batch size, comma separated: "
                   "none (distill='none'), bfloat16 (default both; --quick: none)")
    p.add_argument("--reps", type=int, default=10, help="timed calls per measurement (median reported)")
    p.add_argument("--max-s", type=float, default=2.0, help="at most this many seconds of timed calls per stage")
    p.add_argument("--min-reps", type=int, default=3,
                   help="timed calls per measurement at least (0: time the first, cold call only; --quick)")
    p.add_argument("--compile-workers", type=int, default=min(8, os.cpu_count() or 1))
    p.add_argument("--budget-s", type=float, default=200.0,
                   help="run the next batch size only before this time (s since start; all are compiled up front)")
    p.add_argument("--trace", default=None, help="write a jax.profiler trace of one whole step per batch under DIR")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.quick:
        a.preset = a.preset or "tiny"
        a.batches = a.batches or "1"
        a.reps, a.max_s, a.min_reps = 3, 0.5, 0
        a.variants = "none" if a.variants is None else a.variants
    a.preset = a.preset or "paper"
    a.variants = "none,bfloat16" if a.variants is None else a.variants
    a.batches = [int(x) for x in (a.batches or "1,4").split(",") if x.strip()]
    a.variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    return a


# ------------------------------------------------------------------------------------------------ helpers


def measure_step(compiled, state, rest_args, reps: int, max_s: float, min_reps: int = 3):
    """``measure`` for a train step that donates its state: the state is threaded through the calls (one untimed
    warm-up call first). Returns (median ms, calls timed, final state, last loss)."""
    import jax

    def call(state):
        t = time.perf_counter()
        state, m = compiled(state, *rest_args)
        jax.block_until_ready((state, m))
        return state, m, time.perf_counter() - t

    state, m, one = call(state)
    if min_reps == 0:  # smoke test: the first (cold) call is the measurement
        return one * 1e3, 1, state, float(m["loss"])
    state, m, one = call(state)
    ts = [one]
    n = max(min_reps, min(reps, int(max_s / max(one, 1e-6))))
    for _ in range(n - 1):
        state, m, dt = call(state)
        ts.append(dt)
    return statistics.median(ts) * 1e3, n, state, float(m["loss"])


def abstract(tree):
    import jax

    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)


def random_like(tree, seed: int):
    """Pseudo-random values in [-0.5, 0.5) with the shapes / float dtypes of ``tree`` (the cotangents of the fwd+bwd
    stages), from one jitted program: the classic fract(sin(i) * 43758.5) hash of the flat index, which compiles and
    runs in no time (threefry bits of 5-D shapes compile slowly on XLA:CPU); any generic values do here."""
    import jax
    import jax.numpy as jnp

    leaves, tdef = jax.tree_util.tree_flatten(tree)
    specs = tuple((tuple(x.shape), np.dtype(x.dtype)) for x in leaves)

    def gen():
        out = []
        for i, (shape, dtype) in enumerate(specs):
            x = jnp.arange(int(np.prod(shape)), dtype=jnp.float32) * 12.9898 + (seed + 7.31 * i)
            h = jnp.sin(x) * 43758.5453
            out.append((h - jnp.floor(h) - 0.5).astype(dtype).reshape(shape))
        return out

    return jax.tree_util.tree_unflatten(tdef, jax.jit(gen)())


def temp_mb(compiled) -> float | None:
    try:
        ma = compiled.memory_analysis()
        return (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20 if ma is not None else None
    except Exception:
        return None


@dataclass
class Stage:
    name: str
    fn: object
    ins: tuple
    outs: tuple
    ct: tuple = ()  # outputs of ``fn`` given a random cotangent, stored as "ct_<name>" (for the "_fb" stage)
    timed: bool = True


@dataclass
class Result:
    batch: int
    fwd: dict = field(default_factory=dict)
    fb: dict = field(default_factory=dict)
    reps: dict = field(default_factory=dict)
    compile_s: dict = field(default_factory=dict)
    steps: dict = field(default_factory=dict)  # variant -> ms
    step_mb: dict = field(default_factory=dict)
    step_loss: dict = field(default_factory=dict)
    checks: list = field(default_factory=list)
    errors: dict = field(default_factory=dict)
    compile_wall: float = 0.0
    trace_summary: list = field(default_factory=list)


# ------------------------------------------------------------------------------------------------ models


class Setup:
    """The policy (main config and variants), the teacher, their states, and the optimizer."""

    def __init__(self, args):
        import jax
        from flax import nnx

        from experiments import configs
        from gem3d_jax.policy import train_step as ts_lib
        from gem3d_jax.policy.model import PolicyModel, count_params
        from gem3d_jax.pretrain.model import Extractor3D
        from gem3d_jax.train_utils import cpu_compile_options

        self.args = args
        self.pre_run = configs.pretrain_preset(args.preset)
        self.pol_run = configs.policy_preset(args.preset)
        self.cfg = self.pol_run.policy
        if self.cfg.action_head != "discrete":
            raise SystemExit("the stage split covers action_head='discrete' (the paper's PerAct heads) only")
        self.options = cpu_compile_options(fast=True)
        variants = {"main": self.cfg}
        for v in args.variants:
            if v == "none":
                variants[v] = self.cfg.replace(distill="none")
            elif v == "bfloat16":
                variants[v] = self.cfg.replace(dtype="bfloat16")
            else:
                raise SystemExit(f"unknown variant {v!r} (none, bfloat16)")
        self.variants = variants
        # Every init is one jitted program; lower them all, compile in parallel, run.
        boxes, lowered = {}, {}

        def init_policy(cfg, box):
            def build():
                box["gd"], st = ts_lib.init_train_state(PolicyModel(cfg, rngs=nnx.Rngs(args.seed)), cfg)
                return st
            return build

        for name, cfg in variants.items():
            boxes[name] = {}
            lowered[name] = jax.jit(init_policy(cfg, boxes[name])).lower()
        self.t_cfg = self.pre_run.model.extractor
        if self.cfg.uses_teacher or any(c.uses_teacher for c in variants.values()):
            ts_lib.check_teacher_config(self.t_cfg, self.cfg)
            boxes["teacher"] = {}

            def build_teacher():
                boxes["teacher"]["gd"], st = nnx.split(Extractor3D(self.t_cfg, rngs=nnx.Rngs(args.seed + 1)))
                return st

            lowered["teacher"] = jax.jit(build_teacher).lower()
        t = time.perf_counter()
        comp = compile_all(lowered, args.compile_workers, self.options)
        self.init_compile_s = time.perf_counter() - t
        self.states = {}
        for name, (c, _) in comp.items():
            if isinstance(c, Exception):
                raise c
            self.states[name] = (boxes[name]["gd"], c())
        self.teacher = self.states.get("teacher")
        self.gd, self.ts = self.states["main"]
        self.model = nnx.merge(self.gd, self.ts.params, self.ts.rest)
        self.num_params = count_params(self.model)
        self.teacher_params = (int(sum(np.prod(x.shape) for x in jax.tree.leaves(self.teacher[1])))
                               if self.teacher else 0)

    def batch(self, b: int):
        import jax

        from benchmarks.bench_scaling import _policy_batch

        return jax.device_put(_policy_batch(self.cfg, self.pol_run, b, np.random.default_rng(self.args.seed + b)))


# ------------------------------------------------------------------------------------------------ stages


def build_graph(su: Setup, b: int, detail: bool) -> tuple[list, dict]:
    """The stage chain at batch b and its starting environment (name -> array tree)."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx
    from jax.flatten_util import ravel_pytree

    from gem3d_jax import geometry as geo
    from gem3d_jax.policy import labels as lab
    from gem3d_jax.policy import train_step as ts_lib
    from gem3d_jax.policy.distill import distill_lambda, distill_terms, teacher_tokens
    from gem3d_jax.policy.encoder import lrelu, voxelize_batch
    from gem3d_jax.policy.heads import pooled_features
    from gem3d_jax.policy.model import PolicyOutputs

    cfg, model = su.cfg, su.model
    with_next = cfg.distill == "multi_step"
    use_teacher = cfg.uses_teacher
    use_dropout = cfg.input_dropout > 0 or cfg.attn_dropout > 0
    L, g = cfg.max_lang_len, cfg.grid
    T = cfg.spatial_softmax_temp
    R = cfg.rot_bins

    # sub-modules as (graphdef, params, rest): the params / rest go in the environment, the graphdefs stay here
    env = dict(batch=su.batch(b), key=jax.random.key(su.args.seed), step=su.ts.step, params=su.ts.params,
               rest=su.ts.rest, opt_state=su.ts.opt_state)
    parts = {}
    for name in ("encoder", "perceiver", "trans_head", "mlp", "distill_proj"):
        mod = getattr(model, name)
        if mod is not None:
            parts[name], env[f"{name}_p"], env[f"{name}_r"] = nnx.split(mod, nnx.Param, ...)
    if use_teacher:
        t_gd, env["t_state"] = su.teacher

    merge = lambda name, p, r: nnx.merge(parts[name], p, r)  # noqa: E731

    def vjp_fn(f, n_diff):
        """fwd+bwd of ``f(*diff, *rest) -> outputs``: VJP w.r.t. the first n_diff arguments, cotangent last."""
        def fb(*a):
            diff, rest, ct = a[:n_diff], a[n_diff:-1], a[-1]
            _, vjp = jax.vjp(lambda *d: f(*d, *rest), *diff)
            return vjp(ct)
        return fb

    # ---- augmentation + labels (compute_loss's key split)
    def augment(batch, key):
        key_aug, key_drop = jax.random.split(key)
        if cfg.augment:
            batch, _ = ts_lib.augment_batch(batch, key_aug, cfg, with_next=with_next)
        labels = lab.encode_action(batch["action_pos"], batch["action_quat"], batch["action_grip"],
                                   batch["action_coll"], cfg.bounds_array, cfg.D, cfg.rot_res_deg)
        kd = key_drop if use_dropout else None
        return batch, labels, kd

    def voxelise(ab):
        return (voxelize_batch(ab["rgb"], ab["points"], ab["valid"], cfg.bounds_array, cfg.D),)

    def encoder(p, r, ab):
        e = merge("encoder", p, r)(ab["rgb"], ab["points"], ab["valid"], ab["proprio"], ab["lang_ids"],
                                   ab["lang_mask"])
        return e["d0"], e["x_t"], e["seq"], e["seq_mask"]

    def encoder_diff(p, r, ab):
        return encoder(p, r, ab)[:3]

    def perceiver(p, seq, r, mask, kd):
        out, _ = merge("perceiver", p, r)(seq, mask, key=kd)
        return (out,)

    def perceiver_out(p, seq, r, mask, kd):
        out = perceiver(p, seq, r, mask, kd)[0]
        x_next = out[:, L:]
        return out, x_next, x_next.reshape(x_next.shape[0], g, g, g, x_next.shape[-1])

    def head(p, x_grid, d0, r):
        return merge("trans_head", p, r)(x_grid, d0)

    def upsample(p, x_grid, r):  # TranslationHead.__call__ up to h
        h_mod = merge("trans_head", p, r)
        bb, D = x_grid.shape[0], g * h_mod.patch
        if h_mod.upsample == "peract":
            h = lrelu(h_mod.up_a(x_grid))
            h = jax.image.resize(h, (bb, D, D, D, h.shape[-1]), method="trilinear")
            return (lrelu(h_mod.up_b(h)),)
        return (lrelu(h_mod.up_t(x_grid)),)

    def fullres(p, d0, h, r):  # TranslationHead.__call__ from h
        h_mod = merge("trans_head", p, r)
        u = lrelu(h_mod.final(jnp.concatenate([d0.astype(h.dtype), h], axis=-1)))
        return h_mod.trans(u)[..., 0].astype(jnp.float32), u

    def mlp(p, d0, x_grid, u, r):
        return (merge("mlp", p, r)(pooled_features([d0, x_grid, u], T)),)

    def pooled(d0, x_grid, u):
        return (pooled_features([d0, x_grid, u], T),)

    def teacher_inputs(ab):
        if with_next:
            cat = lambda a, n: jnp.concatenate([ab[a], ab[n]], axis=0)  # noqa: E731
            return cat("rgb", "next_rgb"), cat("points", "next_points"), cat("valid", "next_valid")
        return ab["rgb"], ab["points"], ab["valid"]

    def teacher(ts_, rgb2, pts2, val2):
        t = nnx.merge(t_gd, jax.lax.stop_gradient(ts_))
        F, _ = t(rgb2, pts2, val2)
        return (jax.lax.stop_gradient(teacher_tokens(F.astype(jnp.float32), cfg.patch)),)

    # Extractor3D.__call__ piece by piece
    def t_cnn(ts_, rgb2):
        return (nnx.merge(t_gd, ts_).encoder2d(rgb2),)

    def t_sample(ts_, rgb2, pts2, val2, f2d):
        return nnx.merge(t_gd, ts_).sample_points(rgb2, pts2, val2, f2d)

    def t_volumes(sp, sc, sf, smask):
        bnd, D = su.t_cfg.bounds_array(), su.t_cfg.D
        occ = jax.vmap(lambda p_, c_, m_: geo.occupancy_volume(p_, c_, m_, bnd, D))(sp, sc, smask)
        fvol = jax.vmap(lambda p_, f_, m_: geo.feature_volume(p_, f_, m_, bnd, D))(sp, sf, smask)
        return (jnp.concatenate([occ, fvol.astype(occ.dtype)], axis=-1),)

    def t_unet(ts_, x):
        return (nnx.merge(t_gd, ts_).unet(x),)

    def t_tokens(F, count):
        ok = count >= su.t_cfg.min_points
        F = jnp.where(ok[:, None, None, None, None], F, 0.0)
        return (teacher_tokens(F.astype(jnp.float32), cfg.patch),)

    def loss(dp_p, trans, o, x_t, x_next, dp_r, labels, ref, ab, step):
        bb = trans.shape[0]
        z_t = z_next = None
        if use_teacher:
            dp = merge("distill_proj", dp_p, dp_r)
            z_t, z_next = dp(x_t.astype(jnp.float32)), dp(x_next.astype(jnp.float32))
        out = PolicyOutputs(trans=trans, rot=o[:, :3 * R].reshape(bb, 3, R), grip=o[:, 3 * R:3 * R + 2],
                            coll=o[:, 3 * R + 2:3 * R + 4], l2=None, x_t=x_t, x_next=x_next, z_t=z_t, z_next=z_next)
        metrics = ts_lib._action_terms(out, labels, ab, cfg)
        total = metrics["loss_action"]
        if use_teacher:
            lam = distill_lambda(step, cfg.total_steps, cfg.lambda_schedule)
            dist = distill_terms(z_t, ref[:bb], z_next, ref[bb:]) if with_next else distill_terms(z_t, ref)
            total = total + lam * dist["distill"]
        return total

    def loss_fb(dp_p, trans, o, x_t, x_next, dp_r, labels, ref, ab, step):
        return jax.grad(loss, argnums=(0, 1, 2, 3, 4))(dp_p, trans, o, x_t, x_next, dp_r, labels, ref, ab, step)

    def forward(params, rest, t_state, batch, key, step):
        return (ts_lib.compute_loss(params, rest, t_state, batch, key, step, graphdef=su.gd,
                                    teacher_graphdef=t_gd if use_teacher else None, cfg=cfg)[0],)

    tx = ts_lib.make_optimizer(cfg)

    def optimizer(params, opt_state, grads):
        p_flat, unravel = ravel_pytree(params)
        g_flat, _ = ravel_pytree(grads)
        updates, opt_state = tx.update(g_flat, opt_state, p_flat)
        p_flat = optax.apply_updates(p_flat, updates)
        norms = (optax.global_norm(g_flat), optax.global_norm(p_flat), optax.global_norm(updates))
        per_module = getattr(ts_lib, "module_grad_norms", None)  # the step's per-module norms, where it has them
        return unravel(p_flat), opt_state, norms, (per_module(grads) if per_module else {})

    S = Stage
    st = [
        S("augment", augment, ("batch", "key"), ("ab", "labels", "kd")),
        S("encoder", encoder, ("encoder_p", "encoder_r", "ab"), ("d0", "x_t", "seq", "seq_mask"),
          ct=("d0", "x_t", "seq")),
        S("encoder_fb", vjp_fn(encoder_diff, 1), ("encoder_p", "encoder_r", "ab", "ct_encoder"), ("g_enc",)),
        S("perceiver", perceiver_out, ("perceiver_p", "seq", "perceiver_r", "seq_mask", "kd"),
          ("pout", "x_next", "x_grid"), ct=("pout",)),
        S("perceiver_fb", vjp_fn(perceiver, 2), ("perceiver_p", "seq", "perceiver_r", "seq_mask", "kd",
                                                 "ct_perceiver"), ("g_per_p", "g_per_seq")),
        S("head", head, ("trans_head_p", "x_grid", "d0", "trans_head_r"), ("trans", "u"), ct=("trans", "u")),
        S("head_fb", vjp_fn(head, 3), ("trans_head_p", "x_grid", "d0", "trans_head_r", "ct_head"),
          ("g_head_p", "g_head_x", "g_head_d0")),
        S("mlp", mlp, ("mlp_p", "d0", "x_grid", "u", "mlp_r"), ("o",), ct=("o",)),
        S("mlp_fb", vjp_fn(mlp, 4), ("mlp_p", "d0", "x_grid", "u", "mlp_r", "ct_mlp"),
          ("g_mlp_p", "g_mlp_d0", "g_mlp_x", "g_mlp_u")),
    ]
    if use_teacher:
        st += [
            S("teacher_in", teacher_inputs, ("ab",), ("rgb2", "pts2", "val2"), timed=False),
            S("teacher", teacher, ("t_state", "rgb2", "pts2", "val2"), ("ref",)),
        ]
    else:
        env["ref"] = None
    st += [
        S("loss", lambda *a: (loss(*a),), ("distill_proj_p", "trans", "o", "x_t", "x_next", "distill_proj_r",
                                          "labels", "ref", "ab", "step"), ("loss_chain",)),
        S("loss_fb", loss_fb, ("distill_proj_p", "trans", "o", "x_t", "x_next", "distill_proj_r", "labels", "ref",
                               "ab", "step"), ("g_loss",)),
        S("forward", forward, ("params", "rest", "t_state", "batch", "key", "step"), ("loss_fwd",)),
        # the parameters stand in for the gradients (same tree; the values do not change the cost)
        S("optimizer", optimizer, ("params", "opt_state", "params"), ("p_new", "o_new", "norms", "module_norms")),
    ]
    if not use_teacher:
        env["t_state"] = None
        env["distill_proj_p"] = env["distill_proj_r"] = None
    if detail:
        st += [
            S("voxelise", voxelise, ("ab",), ("vol",)),
            S("upsample", upsample, ("trans_head_p", "x_grid", "trans_head_r"), ("h",), ct=("h",)),
            S("upsample_fb", vjp_fn(upsample, 2), ("trans_head_p", "x_grid", "trans_head_r", "ct_upsample"),
              ("g_up_p", "g_up_x")),
            S("fullres", fullres, ("trans_head_p", "d0", "h", "trans_head_r"), ("trans_fr", "u_fr"),
              ct=("trans_fr", "u_fr")),
            S("fullres_fb", vjp_fn(fullres, 3), ("trans_head_p", "d0", "h", "trans_head_r", "ct_fullres"),
              ("g_fr_p", "g_fr_d0", "g_fr_h")),
            S("pooled", pooled, ("d0", "x_grid", "u"), ("feats",), ct=("feats",)),
            S("pooled_fb", vjp_fn(pooled, 3), ("d0", "x_grid", "u", "ct_pooled"),
              ("g_pool_d0", "g_pool_x", "g_pool_u")),
        ]
        if use_teacher:
            st += [
                S("t_cnn", t_cnn, ("t_state", "rgb2"), ("f2d",)),
                S("t_sample", t_sample, ("t_state", "rgb2", "pts2", "val2", "f2d"), ("sp", "smask", "sc", "sf",
                                                                                      "count")),
                S("t_volumes", t_volumes, ("sp", "sc", "sf", "smask"), ("tvol",)),
                S("t_unet", t_unet, ("t_state", "tvol"), ("F",)),
                S("t_tokens", t_tokens, ("F", "count"), ("ref_detail",)),
            ]
    return st, env


@dataclass
class Prepared:
    """One batch size, lowered: the stage chain, its environment, the lowered programs and the whole steps."""

    res: Result
    graph: list
    env: dict
    lowered: dict
    steps: dict
    lower_s: float


def prepare_batch(su: Setup, b: int, detail: bool, variants: list) -> Prepared:
    """Builds the chain at batch b and lowers every program on abstract inputs (the random cotangents of the
    fwd+bwd stages are made here, from the output shapes of the stage before)."""
    import jax

    from gem3d_jax.policy import train_step as ts_lib

    args = su.args
    graph, env = build_graph(su, b, detail)
    aenv = {k: (None if v is None else abstract(v)) for k, v in env.items()}
    lowered = {}
    t = time.perf_counter()
    for i, s in enumerate(graph):
        a_in = [aenv[k] for k in s.ins]
        if s.timed:  # trace once: the lowered program gives the output shapes too
            lowered[s.name] = jax.jit(s.fn).lower(*a_in)
            out = lowered[s.name].out_info
        else:
            out = jax.eval_shape(s.fn, *a_in)
        aenv.update(zip(s.outs, out))
        if s.ct:
            env[f"ct_{s.name}"] = random_like(tuple(aenv[k] for k in s.ct), args.seed + 100 + i)
            aenv[f"ct_{s.name}"] = abstract(env[f"ct_{s.name}"])
    # whole steps (state donated: each run gets its own copy of the state)
    steps = {}
    for v in (["main"] + [x for x in variants if x in su.variants]):
        vcfg = su.variants[v]
        gd, ts = su.states[v]
        step = ts_lib.make_train_step(gd, vcfg, su.teacher if vcfg.uses_teacher else None)
        extra = (step.teacher_state,)
        steps[v] = (ts, extra)
        lowered[f"step:{v}"] = step.jitted.lower(ts, env["batch"], env["key"], *extra)
    return Prepared(Result(batch=b), graph, env, lowered, steps, time.perf_counter() - t)


def run_batch(su: Setup, prep: Prepared, compiled: dict) -> Result:
    """Runs the chain of one batch size on real arrays, timing each compiled stage, then the whole steps."""
    import jax

    args, res, graph, env, steps = su.args, prep.res, prep.graph, prep.env, prep.steps
    b = res.batch
    batch = env["batch"]
    for name, (c, cs) in compiled.items():
        res.compile_s[name] = cs
        if isinstance(c, Exception):
            res.errors[name] = f"compile: {type(c).__name__}: {str(c)[:300]}"
            log(f"  {name}: {res.errors[name]}")
    # run the chain on real arrays, timing each stage
    for s in graph:
        xs = [env[k] for k in s.ins]
        c = compiled.get(s.name, (None,))[0] if s.timed else jax.jit(s.fn)
        if isinstance(c, Exception) or c is None:
            continue
        try:
            t = time.perf_counter()
            env.update(zip(s.outs, jax.block_until_ready(c(*xs))))
            cold = (time.perf_counter() - t) * 1e3
            if s.timed:  # --quick (min_reps 0): the first (cold) call is the measurement
                ms, n = measure(c, xs, args.reps, args.max_s, args.min_reps) if args.min_reps else (cold, 1)
                base = s.name[:-3] if s.name.endswith("_fb") else s.name
                (res.fb if s.name.endswith("_fb") else res.fwd)[base] = ms
                res.reps[s.name] = n
        except Exception as e:
            res.errors[s.name] = f"run: {type(e).__name__}: {str(e)[:300]}"
            log(f"  {s.name}: {res.errors[s.name]}")
    if "loss_chain" in env and "loss_fwd" in env:
        a, r = float(env["loss_chain"]), float(env["loss_fwd"])
        res.checks.append(f"batch {b}: loss of the stage chain {a:.6g} vs compute_loss {r:.6g} "
                          f"(|diff| {abs(a - r):.2e})")
    if "trans_fr" in env and "trans" in env:
        d = float(np.max(np.abs(np.asarray(env["trans_fr"]) - np.asarray(env["trans"]))))
        res.checks.append(f"batch {b}: upsampling + full-res convs vs translation head logits max |diff| {d:.2e}")
    if "ref_detail" in env and env.get("ref") is not None:
        d = float(np.max(np.abs(np.asarray(env["ref_detail"]) - np.asarray(env["ref"]))))
        res.checks.append(f"batch {b}: teacher sub-stage chain vs teacher tokens max |diff| {d:.2e}")
    # whole steps, after the stages (their donated state copies are independent of the stage inputs)
    for v, (ts, extra) in steps.items():
        c = compiled[f"step:{v}"][0]
        if isinstance(c, Exception):
            continue
        try:
            state = jax.tree_util.tree_map(lambda x: x.copy(), ts)
            ms, n, state, lv = measure_step(c, state, (batch, env["key"]) + extra, args.reps, args.max_s,
                                               args.min_reps)
            res.steps[v], res.reps[f"step:{v}"], res.step_loss[v] = ms, n, lv
            res.step_mb[v] = temp_mb(c)
            if args.trace and v == "main":
                d = os.path.join(args.trace, f"policy_step_b{b}")
                try:
                    with jax.profiler.trace(d):
                        state, m = c(state, batch, env["key"], *extra)
                        jax.block_until_ready(m)
                    res.checks.append(f"batch {b}: trace of one step in {d}")
                    from benchmarks.profile_splat import summarise_trace

                    res.trace_summary = summarise_trace(d, top=20)
                except Exception as e:
                    res.checks.append(f"batch {b}: trace failed ({type(e).__name__}: {str(e)[:150]})")
            del state
        except Exception as e:
            res.errors[f"step:{v}"] = f"run: {type(e).__name__}: {str(e)[:300]}"
            log(f"  step {v}: {res.errors[f'step:{v}']}")
    return res


# ------------------------------------------------------------------------------------------------ report


def sums(r: Result) -> tuple[float | None, float | None]:
    """Sums of the main (non-detail) stages; a stage that failed makes its sum unknown (None), a stage the config
    does not have (the teacher with distill='none') is left out."""
    def total(vals):
        return None if any(v is None for v in vals) else sum(vals)

    failed = lambda k: any(e.split("_fb")[0].split(":")[0] == k for e in r.errors)  # noqa: E731
    fwd, fb = [], []
    for k, _, det, bw in ROWS:
        if det or (k not in r.fwd and not failed(k)):
            continue
        if k != "optimizer":
            fwd.append(r.fwd.get(k))
        fb.append(r.fb.get(k) if bw else r.fwd.get(k))
    return total(fwd), total(fb)


def table(su: Setup, results: list, notes: list, full: bool) -> str:
    import jax

    cfg = su.cfg

    def ms(x):
        return "-" if x is None else (f"{x:.3f}" if x < 1 else (f"{x:.2f}" if x < 100 else f"{x:.1f}"))

    device = str(jax.devices()[0].device_kind)
    lines = [f"## Policy train step breakdown, preset `{su.args.preset}` ({device}, jax {jax.__version__})", ""]
    if full:
        lines += [
            f"Command: `python -m benchmarks.profile_policy_step {' '.join(sys.argv[1:])}`. Policy: D={cfg.D}, patch "
            f"{cfg.patch} ({cfg.num_tokens} tokens + {cfg.max_lang_len} language), {cfg.num_latents} latents x "
            f"{cfg.latent_dim}, depth {cfg.depth}, upsample '{cfg.upsample}', distill '{cfg.distill}', dtype "
            f"{cfg.dtype}, dropout {cfg.input_dropout}/{cfg.attn_dropout}, {su.num_params:,} parameters; teacher "
            f"Extractor3D D={su.t_cfg.D}, N={su.t_cfg.fps_sample_num}, U-Net {su.t_cfg.unet_channels} -> "
            f"{su.t_cfg.feat_dim}, {su.teacher_params:,} parameters. Images {su.pol_run.collect.height}x"
            f"{su.pol_run.collect.width}. Milliseconds, median of up to {su.args.reps} calls (at most "
            f"{su.args.max_s} s per measurement); fwd+bwd = VJP w.r.t. parameters and differentiable inputs.", ""]
    cols = []
    for r in results:
        cols += [f"B={r.batch} fwd", f"B={r.batch} fwd+bwd"]
    if full:
        cols += [f"B={r.batch} compile s" for r in results]
    lines += ["| stage | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]

    def add(label, vals):
        lines.append(f"| {label} | " + " | ".join(vals) + " |")

    def comp(r, *names):
        v = [r.compile_s[n] for n in names if n in r.compile_s]
        return f"{max(v):.1f}" if v else "-"

    for key, label, det, bw in ROWS:
        if det and not any(key in r.fwd for r in results):
            continue
        vals = []
        for r in results:
            f = r.fwd.get(key)
            if key == "optimizer":
                vals += ["-", ms(f)]
            else:
                vals += [ms(f), ms(r.fb.get(key)) if bw else (ms(f) + " (no grad)" if f is not None else "-")]
        if full:
            vals += [comp(r, key, key + "_fb") for r in results]
        add(label, vals)
    ss = [sums(r) for r in results]
    vals = []
    for s in ss:
        vals += [ms(s[0]), ms(s[1])]
    add("**sum of stages**", vals + (["-"] * len(results) if full else []))
    vals = []
    for r in results:
        vals += [ms(r.fwd.get("forward")), "-"]
    add("**compute_loss forward (one program)**", vals + ([comp(r, "forward") for r in results] if full else []))
    labels = {"main": f"**whole train step** ({cfg.distill}, {cfg.dtype})", "none": "whole step, distill='none'",
              "bfloat16": f"whole step, dtype=bfloat16 ({cfg.distill})"}
    for v in ["main"] + [x for x in su.args.variants if x in su.variants]:
        vals = []
        for r in results:
            vals += ["-", ms(r.steps.get(v))]
        add(labels[v], vals + ([comp(r, f"step:{v}") for r in results] if full else []))
    vals = []
    for r in results:
        st, fw, op = r.steps.get("main"), r.fwd.get("forward"), r.fwd.get("optimizer")
        vals += ["-", ms(st - fw - op) if None not in (st, fw, op) else "-"]
    add("backward (derived: step - forward - optimizer)", vals + (["-"] * len(results) if full else []))
    if full:
        lines += ["", "Whole steps: device memory of the compiled program (temporaries + outputs, MiB) and the loss "
                      "of the last timed step:", ""]
        for r in results:
            for v, t in r.steps.items():
                mb = r.step_mb.get(v)
                lines.append(f"- B={r.batch} {v}: {ms(t)} ms, "
                             f"{'-' if mb is None else f'{mb:,.0f}'} MiB, loss {r.step_loss.get(v, float('nan')):.4g}")
        lines += ["", f"Compile wall time: {results[0].compile_wall if results else 0:.0f} s for all programs of "
                  f"every batch size ({su.args.compile_workers} threads; per-program seconds above overlap); model "
                  f"inits {su.init_compile_s:.0f} s.", ""]
        for r in results:
            if r.trace_summary:
                lines += [f"Device events of one whole step, B={r.batch} (jax.profiler):", ""] + r.trace_summary + [""]
        checks = [c for r in results for c in r.checks]
        if checks:
            lines += ["Checks:", ""] + [f"- {c}" for c in checks] + [""]
    errs = list(notes) + [f"B={r.batch} {k}: {v}" for r in results for k, v in r.errors.items()]
    if errs:
        lines += ["", "Notes:", ""] + [f"- {e}" for e in errs]
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    log(f"jax {jax.__version__}, {jax.default_backend()}, devices {jax.devices()}")
    su = Setup(args)
    log(f"preset {args.preset}: {su.num_params:,} policy parameters, teacher {su.teacher_params:,}; inits compiled in "
        f"{su.init_compile_s:.1f} s")
    results, notes = [], []
    # Lower every batch size, then compile all programs at once (longest first), then run them batch by batch.
    preps = []
    for i, b in enumerate(args.batches):
        try:
            preps.append(prepare_batch(su, b, detail=i == 0, variants=args.variants if i == 0 else []))
            log(f"batch {b}: lowered {len(preps[-1].lowered)} programs in {preps[-1].lower_s:.1f} s")
        except Exception as e:
            notes.append(f"batch {b}: lowering failed: {type(e).__name__}: {str(e)[:300]}")
            log(notes[-1])
            traceback.print_exc()
    everything = {(p.res.batch, n): low for p in preps for n, low in p.lowered.items()}
    order = sorted(everything, key=lambda k: (not k[1].startswith("step:"), k[1] != "forward"))
    t = time.perf_counter()
    compiled = compile_all({k: everything[k] for k in order}, args.compile_workers, su.options)
    wall = time.perf_counter() - t
    log(f"compiled {len(everything)} programs in {wall:.1f} s ({args.compile_workers} threads)")
    for p in preps:
        b = p.res.batch
        p.res.compile_wall = wall
        if p is not preps[0] and time.perf_counter() - T0 > args.budget_s:
            notes.append(f"batch {b}: not run (past the time budget of {args.budget_s:.0f} s)")
            log(notes[-1])
            continue
        log(f"batch {b}: running")
        try:
            r = run_batch(su, p, {n: c for (bb, n), c in compiled.items() if bb == b})
        except Exception as e:
            notes.append(f"batch {b}: failed: {type(e).__name__}: {str(e)[:300]}")
            log(notes[-1])
            traceback.print_exc()
            continue
        finally:
            p.env = p.lowered = None  # free this batch's arrays before the next
        results.append(r)
        f, fb = sums(r)
        log(f"  batch {b}: sum of fwd stages {f}, forward {r.fwd.get('forward')}, sum of fwd+bwd stages {fb}, "
            f"steps {r.steps} ms")
        for c in r.checks:
            log("  " + c)
        if args.out:
            with open(args.out, "w") as fh:
                fh.write(table(su, results, notes, full=True))
    print(table(su, results, notes, full=False), flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table(su, results, notes, full=True))
        log(f"wrote {args.out}")
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
