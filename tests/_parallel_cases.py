"""The multi-device cases behind tests/test_parallel.py, run in subprocesses with forced CPU host devices.

    python tests/_parallel_cases.py CASE OUTDIR [--devices N]

CASE: 'pretrain' (GEM3D steps on 1 vs 2 devices, checkpoint 2 -> 1), 'policy_env' (policy steps on 1 vs 2 devices,
env scenes, the sharded renderer) or 'restore' (a fresh 1-device process restores the 2-device checkpoint).
Results go to OUTDIR/CASE.json (numbers only; the assertions live in test_parallel.py). The device count must be set
(``--xla_force_host_platform_device_count``) before jax is imported, which is why this runs as its own process;
the name starts with '_' so that pytest does not collect it.
"""

from __future__ import annotations

import json
import os
import sys
import time
from experiments.configs import gem3d_model, policy_model

CASES = ("pretrain", "policy_env", "restore")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _force_devices(n: int) -> None:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("GEM3D_PROGRESS", "0")


if __name__ == "__main__":  # before anything imports jax
    _n = int(sys.argv[sys.argv.index("--devices") + 1]) if "--devices" in sys.argv else 2
    _force_devices(_n)
    sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

# Tests compile faster at XLA's lowest backend optimisation level; both device counts use the same options.
CO = {"xla_backend_optimization_level": 0}
B = 2  # global batch: one row per device on 2 devices
H = 16


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


def _scalars(m) -> dict:
    return {k: float(v) for k, v in jax.device_get(m).items() if np.ndim(v) == 0}


def _max_abs(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    return max((float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
                for x, y in zip(la, lb)), default=0.0)


def _replicated_everywhere(tree, n: int) -> bool:
    """Every leaf has n addressable shards, each the full array."""
    return all(len(x.addressable_shards) == n and all(s.data.shape == x.shape for s in x.addressable_shards)
               for x in jax.tree.leaves(tree))


# ------------------------------------------------------------------------------------------------- pretraining


def _jit_init(init, abstract: bool = False):
    """(graphdef, state) of ``init() -> (graphdef, state)`` built in one compiled program (eager NNX init compiles
    one small program per parameter shape: ~50 s for GEM3D on 2 cores) or, abstract, as ShapeDtypeStructs."""
    box = {}

    def build():
        box["graphdef"], st = init()
        return st

    state = jax.eval_shape(build) if abstract else jax.jit(build, compiler_options=CO)()
    return box["graphdef"], state


def pretrain_setup(abstract: bool = False):
    """(cfg, optimizer, graphdef, initial TrainState, synthetic batch of B scenes) of a reduced
    gem3d_model("test") (see below); abstract: the state as ShapeDtypeStructs (a restore target)."""
    import dataclasses

    import optax
    from flax import nnx

    from gem3d_jax.pretrain import losses
    from gem3d_jax.pretrain.model import GEM3D, GEM3DConfig

    tiny = gem3d_model("test")
    # gem3d_model("test") with a 2-level U-Net and one SPD stage (27 -> 54 points): every module type of the model
    # is in the step, and its compile time is about half of tiny()'s (which would dominate this test on 2 cores).
    cfg = dataclasses.replace(tiny, extractor=dataclasses.replace(tiny.extractor, unet_channels=(4, 8)),
                              recon=dataclasses.replace(tiny.recon, up_factors=(2,), disp_scales=(0.04,)))
    rng = np.random.default_rng(0)
    lo, hi = cfg.bounds_array()
    pts = rng.uniform(0.6 * lo, 0.6 * hi, size=(B, H, H, 3)).astype(np.float32)
    pts[..., 2] = np.abs(pts[..., 2])
    batch = dict(rgb=rng.uniform(0, 1, (B, H, H, 3)).astype(np.float32), points=pts,
                 valid=rng.uniform(size=(B, H, H)) > 0.1)
    for i, n in enumerate(cfg.stage_sizes):
        g = rng.uniform(0.5 * lo, 0.5 * hi, (B, n, 3)).astype(np.float32)
        g[..., 2] = np.abs(g[..., 2])
        batch[f"gt_points_{i}"] = g
        batch[f"gt_mask_{i}"] = np.ones((B, n), bool)
    losses.validate_batch(batch, cfg, use_render=False)
    opt = optax.adamw(1e-3, weight_decay=1e-4)
    graphdef, state = _jit_init(lambda: losses.init_train_state(GEM3D(cfg, rngs=nnx.Rngs(0)), opt), abstract)
    return cfg, opt, graphdef, state, batch


def case_pretrain(out: str) -> dict:
    from gem3d_jax import checkpoint as ckpt_lib
    from gem3d_jax import parallel, state_io
    from gem3d_jax.pretrain import losses

    res: dict = {"devices": jax.device_count()}
    t0 = time.perf_counter()
    cfg, opt, graphdef, state0, batch = pretrain_setup()
    res["setup_s"] = time.perf_counter() - t0
    raw = losses.make_train_step(graphdef, opt, cfg, None, False, jit=False)
    key = jax.random.key(0)
    meshes = {n: parallel.make_mesh(n) for n in (1, 2)}
    steps = {n: parallel.shard_step(raw, m, compiler_options=CO) for n, m in meshes.items()}
    states, losses_by_n, metrics_by_n = {}, {}, {}
    for n, mesh in meshes.items():
        st = parallel.put_replicated(_copy(state0), mesh)
        b = parallel.put_batch(batch, mesh)
        k = parallel.put_replicated(key, mesh)
        t = time.perf_counter()
        lowered = steps[n].lower(st, b, k)
        res[f"lower_s_{n}"] = time.perf_counter() - t
        text = lowered.compile().as_text()
        res[f"compile_s_{n}"] = time.perf_counter() - t - res[f"lower_s_{n}"]
        res[f"collectives_{n}"] = parallel.collectives(text)
        ls, ms = [], []
        t = time.perf_counter()
        for _ in range(3):
            st, m = steps[n](st, b, k)
            ms.append(_scalars(m))
            ls.append(ms[-1]["loss"])
        res[f"run_s_{n}"] = time.perf_counter() - t
        states[n], losses_by_n[n], metrics_by_n[n] = st, ls, ms
        res[f"rows_{n}"] = {name: parallel.rows_per_device(x) for name, x in b.items()}
    res["losses"] = {str(n): v for n, v in losses_by_n.items()}
    res["max_loss_diff"] = max(abs(a - c) for a, c in zip(losses_by_n[1], losses_by_n[2]))
    res["max_metric_diff"] = max(abs(m1[k] - m2[k]) / max(1.0, abs(m1[k]))  # relative above 1 (norms, psnr)
                                 for m1, m2 in zip(metrics_by_n[1], metrics_by_n[2]) for k in m1)
    res["max_param_diff"] = _max_abs(states[1].params, states[2].params)
    res["state_replicated_2"] = _replicated_everywhere(states[2], 2)

    # checkpoint from 2 devices -> restore on 1 (here, on a 1-device mesh; the 'restore' case does it in a process
    # that has one device only)
    t = time.perf_counter()
    ck_dir = os.path.join(out, "pretrain_run")
    with ckpt_lib.Checkpointer(ck_dir) as ck:
        state_io.save_tree(ck, 3, states[2])
    np.savez(os.path.join(out, "pretrain_state3.npz"),
             **{f"{i:05d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(states[2]))})
    with ckpt_lib.Checkpointer(ck_dir) as ck:
        restored = parallel.restore_on_mesh(ck, _copy(state0), meshes[1])
    res["restore_1_max_diff"] = _max_abs(restored, states[2])
    res["restore_1_devices"] = sorted({str(d) for x in jax.tree.leaves(restored) for d in x.sharding.device_set})
    res["restore_1_step"] = int(restored.step)
    b1 = parallel.put_batch(batch, meshes[1])
    b2 = parallel.put_batch(batch, meshes[2])
    _, m1 = steps[1](restored, b1, parallel.put_replicated(key, meshes[1]))
    _, m2 = steps[2](states[2], b2, parallel.put_replicated(key, meshes[2]))
    res["step4_loss_1_after_restore"] = float(m1["loss"])
    res["step4_loss_2"] = float(m2["loss"])
    res["checkpoint_and_step4_s"] = time.perf_counter() - t
    return res


def case_restore(out: str) -> dict:
    """A process with one device restores the checkpoint written from two."""
    from gem3d_jax import checkpoint as ckpt_lib
    from gem3d_jax import parallel

    res: dict = {"devices": jax.device_count()}
    _, _, _, state0, _ = pretrain_setup(abstract=True)
    mesh = parallel.make_mesh()
    with ckpt_lib.Checkpointer(os.path.join(out, "pretrain_run")) as ck:
        res["steps_on_disk"] = ck.all_steps()
        restored = parallel.restore_on_mesh(ck, state0, mesh)
    with np.load(os.path.join(out, "pretrain_state3.npz")) as z:
        want = [z[f"{i:05d}"] for i in range(len(z.files))]
    got = jax.tree.leaves(restored)
    res["num_leaves"] = [len(got), len(want)]
    res["max_diff"] = max(float(np.max(np.abs(np.asarray(g, np.float64) - w), initial=0.0))
                          for g, w in zip(got, want))
    res["restored_devices"] = sorted({str(d) for x in got for d in x.sharding.device_set})
    res["step"] = int(restored.step)
    return res


# ------------------------------------------------------------------------------------------- policy, envs, render


def policy_setup():
    """(cfg, graphdef, initial TrainState, synthetic batch of B samples) of policy_model("test", distill='none')."""
    from flax import nnx

    from gem3d_jax import geometry as geo
    from gem3d_jax.policy import language, train_step as ts_lib
    from gem3d_jax.policy.model import PolicyConfig, PolicyModel

    sentences = ["pick up the red block", "pick up the blue block"]
    tok = language.Tokenizer(sentences, max_len=8)
    cfg = policy_model("test", vocab_size=tok.vocab_size, distill="none")  # augmentation on: exercises the keys
    rng = np.random.default_rng(1)
    lo, hi = cfg.bounds_array
    hw = 12
    targets = np.array([[0.10, -0.05, 0.12], [-0.12, 0.08, 0.20]], np.float32)
    pts = rng.uniform(lo, hi, size=(B, hw, hw, 3)).astype(np.float32)
    pts[:, hw // 2:] = targets[:, None, None] + rng.normal(0, 0.03, (B, hw - hw // 2, hw, 3)).astype(np.float32)
    ids, mask = tok.encode_batch(sentences)
    quats = np.asarray(geo.euler_xyz_to_quat(jnp.asarray([[180.0, 0.0, 30.0], [175.0, 10.0, -60.0]]), degrees=True))
    batch = dict(rgb=rng.uniform(0, 1, (B, hw, hw, 3)).astype(np.float32), points=pts,
                 valid=np.ones((B, hw, hw), bool), proprio=np.array([[1, .04, .04, 1], [0, 0, 0, .5]], np.float32),
                 lang_ids=np.asarray(ids), lang_mask=np.asarray(mask), action_pos=targets, action_quat=quats,
                 action_grip=np.array([0, 1], np.int32), action_coll=np.array([1, 0], np.int32))
    ts_lib.validate_batch(batch, cfg)
    graphdef, state = _jit_init(lambda: ts_lib.init_train_state(PolicyModel(cfg, rngs=nnx.Rngs(0)), cfg))
    return cfg, graphdef, state, batch


def _policy(res: dict) -> None:
    from gem3d_jax import parallel
    from gem3d_jax.policy import train_step as ts_lib

    cfg, graphdef, state0, batch = policy_setup()
    step = ts_lib.make_train_step(graphdef, cfg, None)
    key = jax.random.key(3)
    losses_by_n, states = {}, {}
    for n in (1, 2):
        mesh = parallel.make_mesh(n)
        fn = parallel.shard_policy_step(step, mesh, compiler_options=CO)
        st = parallel.put_replicated(_copy(state0), mesh)
        b = parallel.put_batch(batch, mesh)
        k = parallel.put_replicated(key, mesh)
        res[f"policy_collectives_{n}"] = parallel.collectives(fn.jitted.lower(st, b, k, None).compile().as_text())
        ls = []
        for _ in range(3):
            st, m = fn(st, b, k)
            ls.append(float(m["loss"]))
        losses_by_n[n], states[n] = ls, st
        res[f"policy_rows_{n}"] = {name: parallel.rows_per_device(x) for name, x in b.items()}
    res["policy_losses"] = {str(n): v for n, v in losses_by_n.items()}
    res["policy_max_loss_diff"] = max(abs(a - c) for a, c in zip(losses_by_n[1], losses_by_n[2]))
    res["policy_max_param_diff"] = _max_abs(states[1].params, states[2].params)
    res["policy_state_replicated_2"] = _replicated_everywhere(states[2], 2)


def _envs(res: dict) -> None:
    """Scene axis of env functions on the mesh: PickBlock's reset (MJX kinematics) and success; the physics
    (``env.execute``) is not compiled here (~30-60 s on 2 cores), it runs through the same ``scene_parallel``."""
    from envs.rollout import compiled
    from envs.tasks.pick_block import PickBlock
    from gem3d_jax import parallel

    mesh = parallel.make_mesh(2)
    env = PickBlock()
    n_scenes = 4
    keys = jax.random.split(jax.random.key(5), n_scenes)
    var = jnp.arange(n_scenes, dtype=jnp.int32) % env.num_variations
    reset = parallel.scene_parallel(env.reset, mesh)
    kk, vv = parallel.put_scenes((keys, var), mesh)
    res["env_reset_collectives"] = parallel.collectives(reset.lower(kk, vv).compile().as_text())
    s = reset(kk, vv)
    ref = jax.jit(jax.vmap(env.reset))(keys, var)  # one device
    strip = lambda t: jax.tree.map(lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(  # noqa: E731
        x.dtype, jax.dtypes.prng_key) else x, t)
    res["env_reset_max_diff"] = _max_abs(strip(s), strip(ref))
    res["env_rows"] = {"qpos": parallel.rows_per_device(s.data.qpos),
                       "key": parallel.rows_per_device(jax.random.key_data(s.key))}
    success = parallel.scene_parallel(env.success, mesh)
    ok = success(s)
    res["env_success_equal"] = bool(np.array_equal(np.asarray(ok), np.asarray(jax.jit(jax.vmap(env.success))(ref))))
    res["env_success_rows"] = parallel.rows_per_device(ok)
    # the shared compiled functions of envs.rollout run sharded too once their inputs are placed
    s2 = compiled(env, "reset")(kk, vv)
    res["env_compiled_rows"] = parallel.rows_per_device(s2.data.qpos)
    res["env_compiled_max_diff"] = _max_abs(strip(s2), strip(ref))
    # an odd number of scenes: pad to the device count, run, unpad
    (k3, v3), n3 = parallel.pad_scenes((keys[:3], var[:3]), 2)
    s3 = parallel.unpad_scenes(reset(*parallel.put_scenes((k3, v3), mesh)), n3)
    res["env_padded"] = [n3, int(k3.shape[0]), int(s3.data.qpos.shape[0])]
    res["env_padded_max_diff"] = _max_abs(s3.data.qpos, ref.data.qpos[:3])
    errors = {}
    for name, call in (("put_batch", lambda: parallel.put_batch({"x": np.zeros((3, 2))}, mesh)),
                       ("scene_parallel", lambda: reset(keys[:3], var[:3]))):
        try:
            call()
        except ValueError as e:
            errors[name] = str(e)
    res["indivisible_errors"] = errors

    # why scene_parallel uses shard_map: a vmapped while_loop with a per-scene trip count
    def geometric(x):
        return jax.lax.while_loop(lambda c: c[0] < x, lambda c: (c[0] + 1.0, c[1] * 1.5), (0.0, 1.0))[1]

    x = parallel.put_scenes(jnp.arange(4.0), mesh)
    res["while_plain_collectives"] = parallel.collectives(jax.jit(jax.vmap(geometric)).lower(x).compile().as_text())
    sp = parallel.scene_parallel(geometric, mesh)
    res["while_scene_parallel_collectives"] = parallel.collectives(sp.lower(x).compile().as_text())
    res["while_values"] = np.asarray(sp(x)).tolist()


def _render(res: dict) -> None:
    """The loss's render_views through sharded_render on 2 devices == through the plain batched renderer on one
    (values and gradients), with no all-gather (the plain renderer under GSPMD gathers the batch)."""
    import functools

    from envs import cameras
    from gem3d_jax import parallel, splat
    from gem3d_jax.pretrain import losses
    from gem3d_jax.splat.types import Gaussians

    mesh = parallel.make_mesh(2)
    rng = np.random.default_rng(2)
    n, v, hw = 48, 2, 16
    g = Gaussians(means=jnp.asarray(rng.uniform(-0.15, 0.15, (B, n, 3)) + [0, 0, 0.1], jnp.float32),
                  quats=jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (B, n, 1)),
                  scales=jnp.asarray(rng.uniform(0.01, 0.04, (B, n, 3)), jnp.float32),
                  opacities=jnp.asarray(rng.uniform(0.3, 0.9, (B, n)), jnp.float32),
                  colors=jnp.asarray(rng.uniform(0, 1, (B, n, 3)), jnp.float32))
    rig = cameras.surround_rig(hw, hw, v)
    K = jnp.broadcast_to(jnp.asarray(rig.K, jnp.float32), (B, v, 3, 3))
    c2w = jnp.broadcast_to(jnp.asarray(rig.cam2world, jnp.float32), (B, v, 4, 4))
    target = jnp.asarray(rng.uniform(0, 1, (B, v, hw, hw, 3)), jnp.float32)
    render_fn = functools.partial(splat.render, backend="tiled", tile_capacity=64)
    sharded = parallel.sharded_render(render_fn, mesh)
    bg = (0.0, 0.0, 0.0)

    def loss(fn, gs, k, c, t):
        return jnp.mean((losses.render_views(fn, gs, k, c, hw, hw, bg) - t) ** 2)

    lp, gp = jax.jit(jax.value_and_grad(functools.partial(loss, render_fn)))(g, K, c2w, target)  # one device
    args = parallel.put_batch((g, K, c2w, target), mesh)
    res["render_collectives_plain"] = parallel.collectives(
        jax.jit(jax.value_and_grad(functools.partial(loss, render_fn))).lower(*args).compile().as_text())
    f = jax.jit(jax.value_and_grad(functools.partial(loss, sharded)))
    ls, gsh = f(*args)
    res["render_loss"] = [float(lp), float(ls)]
    res["render_grad_max_diff"] = _max_abs(gp, gsh)
    res["render_grad_scale"] = max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(gp))
    res["render_rows"] = parallel.rows_per_device(gsh.means)
    res["render_collectives"] = parallel.collectives(f.lower(*args).compile().as_text())
    out = sharded(*args[:1], cameras.Rig(K=args[1], cam2world=args[2]), hw, hw, bg)
    res["render_output_type"] = type(out).__name__
    res["render_overflow_rows"] = parallel.rows_per_device(out.overflow)


def case_policy_env(out: str) -> dict:
    res: dict = {"devices": jax.device_count()}
    for part in (_policy, _envs, _render):
        t = time.perf_counter()
        part(res)
        res[f"time_{part.__name__.strip('_')}"] = time.perf_counter() - t
    return res


def main(argv: list[str]) -> None:
    if len(argv) < 2 or argv[0] not in CASES:
        raise SystemExit(f"usage: python tests/_parallel_cases.py {{{'|'.join(CASES)}}} OUTDIR [--devices N]")
    case, out = argv[0], argv[1]
    os.makedirs(out, exist_ok=True)
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()  # as tests/conftest.py: JAX's persistent cache across processes
    t = time.perf_counter()
    res = {"case_pretrain": case_pretrain, "case_policy_env": case_policy_env, "case_restore": case_restore}[
        f"case_{case}"](out)
    res["wall_s"] = time.perf_counter() - t
    res["cpu_s"] = time.process_time()  # all threads of this process, imports included
    with open(os.path.join(out, f"{case}.json"), "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
