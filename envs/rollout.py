"""Batched rollouts of keyframe sequences, and a cache of compiled env functions.

Compiling MJX physics is the dominant cost on CPU (~30 s per distinct call site of ``mjx.step`` on 2 cores),
so every caller (collection, tests, evaluation, notebooks) goes through ``compiled(env, ...)``: one jitted,
vmapped executable per (env, function, batch size) in a process, and JAX's persistent compilation cache
across processes (``enable_compilation_cache``).
"""

from __future__ import annotations

import os
from typing import Callable

import jax
import jax.numpy as jnp

from envs.world import Dense, KeyframeAction, State, TabletopEnv, physics_options


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache (default: $JAX_COMPILATION_CACHE_DIR or ~/.cache/gem3d_jax/jax)."""
    path = path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.expanduser("~/.cache/gem3d_jax/jax")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def run_keyframes(env: TabletopEnv, state: State, keyframes: KeyframeAction) -> tuple[State, Dense]:
    """Execute a (K,)-stacked KeyframeAction in order. Returns the final state and Dense with (K, T, ...)."""
    return jax.lax.scan(env.execute, state, keyframes)


def expert_episode(env: TabletopEnv, key: jax.Array, variation: jax.Array | None = None):
    """Reset, run the task's scripted expert (one scene; a single traced program).
    Returns (initial state, final state, dense (K,T,...), keyframes)."""
    s0 = env.reset(key, variation)
    kfs = env.expert_keyframes(s0)
    s1, dense = run_keyframes(env, s0, kfs)
    return s0, s1, dense, kfs


class ExpertRunner:
    """Batched expert episodes built from the env's *shared* compiled functions.

    ``runner(keys (B,), variations (B,)) -> (s0, s1, dense (B,K,T,...), kfs (B,K,...))``. The keyframes are run
    from Python, one batched ``execute`` call each, so the physics is compiled once per (env, batch size) and
    shared with evaluation and every other user of ``compiled(env, 'execute')``; tracing the whole episode as
    one program would compile the physics a second time (~1 min on a 2-core CPU) for no speed-up.
    """

    def __init__(self, env: TabletopEnv):
        self.env = env
        self.reset = compiled(env, "reset")
        self.keyframes = compiled(env, "expert_keyframes")
        self.execute = compiled(env, "execute")

    def warmup(self, keys, variations) -> float:
        """Compile everything for this batch size; returns the seconds spent compiling."""
        import time

        t = time.perf_counter()
        s0 = self.reset(keys, variations)
        kfs = self.keyframes(s0)
        kf0 = jax.tree.map(lambda x: x[:, 0], kfs)
        jax.block_until_ready(self.execute.lower(s0, kf0).compile())
        jax.block_until_ready(compiled(self.env, "success").lower(s0).compile())
        return time.perf_counter() - t

    def __call__(self, keys, variations):
        s0 = self.reset(keys, variations)
        kfs = self.keyframes(s0)
        K = jax.tree.leaves(kfs)[0].shape[1]
        s, dense = s0, []
        for k in range(K):
            s, d = self.execute(s, jax.tree.map(lambda x: x[:, k], kfs))
            dense.append(d)
        dense = jax.tree.map(lambda *xs: jnp.stack(xs, 1), *dense)
        return s0, s, dense, kfs


_CACHE: dict = {}


def compiled(env: TabletopEnv, fn_name: str, **static) -> Callable:
    """A batched function of ``env`` built once per process (``jax.jit(jax.vmap(f))`` unless noted).

    fn_name: 'reset' (keys (B,), variations (B,)) | 'execute' (states, keyframes) | 'expert_keyframes' (states)
             | 'expert' (keys, variations) -> (s0, s1, dense, kfs): an ``ExpertRunner`` (not one jitted program)
             | 'success' (states) | 'render' (states, rig; static height/width) | 'render_rigs' (states, rigs (B,...))
             | 'proprio' (states, keyframe index) | 'render_qpos' (qpos (B,nq), geom_rgba (B,ngeom,4), rig).
    static ``fast_compile=True``: compiled with XLA's fast-compile options on a CPU (a separate program); otherwise
    with ``envs.world.physics_options()``.
    """
    fast = static.pop("fast_compile", False)  # True: on a CPU, XLA's fast-compile options (train_utils)
    k = (id(env), fn_name, fast, tuple(sorted(static.items())))
    if k in _CACHE:
        return _CACHE[k][1]
    if fn_name == "expert":
        jf = ExpertRunner(env)
        _CACHE[k] = (env, jf)
        return jf
    if fn_name == "reset":
        f = jax.vmap(env.reset)
    elif fn_name == "execute":
        f = jax.vmap(env.execute)
    elif fn_name == "expert_keyframes":
        f = jax.vmap(env.expert_keyframes)
    elif fn_name == "success":
        f = jax.vmap(env.success)
    elif fn_name == "render":
        h, w = static["height"], static["width"]
        f = jax.vmap(lambda s, rig: env.render(s, rig, h, w), in_axes=(0, None))
    elif fn_name == "render_rigs":  # one rig per scene: K (B,V,3,3), cam2world (B,V,4,4)
        h, w = static["height"], static["width"]
        f = jax.vmap(lambda s, rig: env.render(s, rig, h, w), in_axes=(0, 0))
    elif fn_name == "proprio":
        f = jax.vmap(env.proprio, in_axes=(0, None))
    elif fn_name == "render_qpos":
        h, w = static["height"], static["width"]
        f = jax.vmap(lambda q, rgba, rig: env.render_qpos(q, rig, h, w, rgba), in_axes=(0, 0, None))
    else:
        raise KeyError(f"unknown rollout function {fn_name!r}")
    if fast:  # programs that run a few times (the pretraining evaluation's ground-truth renders)
        from gem3d_jax.train_utils import cpu_compile_options

        opts = cpu_compile_options(fast=True)
    else:
        opts = physics_options()
    jf = jax.jit(f, compiler_options=opts)
    _CACHE[k] = (env, jf)  # keep env alive so id() stays unique
    return jf
