"""Demonstration collection: batched expert rollouts -> keyframes -> re-rendered RGB-D -> episode files.

One batch of scenes runs the task's scripted expert in a single compiled call (reset + K keyframe macro steps,
vmapped). On the host each successful episode's valid frames are concatenated (the reset frame first),
keyframes are discovered by PerAct's rule, and the frames that keep images (0, every 10th, keyframes) are
re-rendered from their stored qpos through the requested rig in batched calls of the ray caster. Failed expert
episodes are counted, not saved. Files are written atomically (envs/episodes.py).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import cameras, episodes, keyframes as kf_lib, rollout


@dataclasses.dataclass
class CollectStats:
    task: str
    attempted: int = 0
    succeeded: int = 0
    saved: list = dataclasses.field(default_factory=list)
    compile_s: float = 0.0
    run_s: float = 0.0

    @property
    def success_rate(self) -> float:
        return self.succeeded / max(self.attempted, 1)

    def summary(self) -> str:
        eps = self.attempted / self.run_s if self.run_s > 0 else float("nan")
        return (
            f"{self.task}: expert success {self.succeeded}/{self.attempted} ({100 * self.success_rate:.1f}%), "
            f"saved {len(self.saved)}, compile {self.compile_s:.1f} s, run {self.run_s:.1f} s ({eps:.2f} episodes/s)"
        )


def _aot(fn, *args):
    """Compile ahead of time; returns (executable, seconds)."""
    t = time.perf_counter()
    exe = fn.lower(*args).compile()
    return exe, time.perf_counter() - t


def _render_frames(env, qpos: np.ndarray, rgba: np.ndarray, rig: cameras.Rig, height: int, width: int, chunk: int,
                   cache: dict):
    """Render (F, nq) qpos with (F, ngeom, 4) colours through the rig in chunks of ``chunk`` frames.
    Returns rgb uint8, depth metres, seg."""
    F = qpos.shape[0]
    fn = rollout.compiled(env, "render_qpos", height=height, width=width)
    if "render" not in cache:
        q0 = jnp.zeros((chunk, qpos.shape[1]), jnp.float32)
        c0 = jnp.zeros((chunk,) + rgba.shape[1:], jnp.float32)
        cache["render"], cache["render_compile_s"] = _aot(fn, q0, c0, rig)
    exe = cache["render"]
    rgbs, depths, segs = [], [], []
    for s in range(0, F, chunk):
        q = qpos[s : s + chunk]
        c = rgba[s : s + chunk]
        n = q.shape[0]
        if n < chunk:
            q = np.concatenate([q, np.repeat(q[-1:], chunk - n, 0)], 0)
            c = np.concatenate([c, np.repeat(c[-1:], chunk - n, 0)], 0)
        obs = exe(jnp.asarray(q, jnp.float32), jnp.asarray(c, jnp.float32), rig)
        rgbs.append(np.asarray(obs.rgb)[:n])
        depths.append(np.asarray(obs.depth)[:n])
        segs.append(np.asarray(obs.seg)[:n])
    rgb = np.clip(np.round(np.concatenate(rgbs) * 255.0), 0, 255).astype(np.uint8)
    return rgb, np.concatenate(depths), np.concatenate(segs)


def episode_arrays(env, s0_qpos, dense_np: dict, kfs_np: dict, success: bool, *, task: str, variation: int, seed: int):
    """Host-side assembly of one episode's frame arrays (no images yet)."""
    valid = dense_np.pop("valid")
    frames = kf_lib.compact_valid(dense_np, valid)
    # Prepend the reset frame (the state before any action).
    first = {
        "qpos": s0_qpos["qpos"],
        "qvel": s0_qpos["qvel"],
        "mocap_pos": s0_qpos["mocap_pos"],
        "mocap_quat": s0_qpos["mocap_quat"],
        "tcp_pos": s0_qpos["tcp_pos"],
        "tcp_quat": s0_qpos["tcp_quat"],
        "finger_pos": s0_qpos["finger_pos"],
        "gripper_open": np.asarray(True),
        "ignore_collisions": np.asarray(False),
    }
    out = {k: np.concatenate([np.asarray(first[k])[None], frames[k]], 0) for k in frames}
    vel = out["qvel"][:, env.gripper_dofs]
    kfs = kf_lib.discover_keyframes(out["gripper_open"], vel)
    out.update(
        format_version=np.asarray(episodes.FORMAT_VERSION),
        task=np.asarray(task),
        expert_version=np.asarray(getattr(env, "expert_version", 1)),
        instruction=np.asarray(env.instruction(variation)),
        variation=np.asarray(variation),
        seed=np.asarray(seed),
        control_dt=np.asarray(env.config.ctrl_dt),
        keyframes=np.asarray(kfs, np.int32),
        expert_pos=kfs_np["pos"],
        expert_quat=kfs_np["quat"],
        expert_open=kfs_np["gripper_open"],
        expert_coll=kfs_np["ignore_collisions"],
        success=np.asarray(success),
    )
    return out


def collect(
    task: str,
    num_episodes: int,
    out_dir: str,
    *,
    views: str = "front",
    height: int = 64,
    width: int = 64,
    batch_size: int = 16,
    seed: int = 0,
    render_chunk: int = 32,
    store_seg: bool = True,
    progress: bool = True,
    env=None,
) -> CollectStats:
    """Collect ``num_episodes`` expert episodes of ``task`` into ``out_dir/<task>/``.

    Variations are spread evenly (episode i gets variation i % num_variations); episode i's env key is
    ``fold_in(key(seed), i)``, so a collection is reproducible and resumable (existing files are kept and
    their episodes skipped). Bad arguments raise ConfigError (the domains of ``gem3d_jax.config.CollectConfig``:
    episodes and batch_size >= 1, an image size of ``IMAGE_SIDE``) before anything is compiled or written.
    """
    import envs as envs_pkg
    from gem3d_jax.config import CollectConfig, count
    from gem3d_jax.errors import ConfigError
    from gem3d_jax.progress import progress_bar

    try:
        CollectConfig(episodes=num_episodes, height=height, width=width, batch_size=batch_size, seed=seed)
    except ConfigError as e:
        raise e.prefixed("", "CollectConfig") from None
    if count().check(render_chunk):
        raise ConfigError("render_chunk", render_chunk, "must be an int >= 1")
    if views not in cameras.RIGS[:2]:
        raise ConfigError("views", views, "must be one of 'front', 'surround8'")
    env = env or envs_pkg.load(task)
    rig = cameras.named_rig(views, height, width)
    names = ["front"] if views == "front" else [f"surround_{i}" for i in range(8)] + ["front"]
    task_dir = os.path.join(out_dir, task)
    os.makedirs(task_dir, exist_ok=True)
    stats = CollectStats(task=task)
    base = jax.random.key(seed)
    todo = [i for i in range(num_episodes) if not os.path.exists(os.path.join(task_dir, f"episode_{seed}_{i:05d}.npz"))]
    stats.saved.extend(os.path.join(task_dir, f"episode_{seed}_{i:05d}.npz") for i in range(num_episodes) if i not in todo)
    B = min(batch_size, max(len(todo), 1))
    expert = rollout.compiled(env, "expert")
    cache: dict = {}
    bar = progress_bar(total=len(todo), desc=f"collect {task}", unit="ep", disable=not progress)
    for start in range(0, len(todo), B):
        idx = todo[start : start + B]
        pad = B - len(idx)
        ids = np.asarray(idx + [idx[-1]] * pad)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(ids))
        var = jnp.asarray(ids % env.num_variations, jnp.int32)
        if "warm" not in cache:
            stats.compile_s = expert.warmup(keys, var)
            cache["warm"] = True
        t = time.perf_counter()
        s0, s1, dense, kfs = expert(keys, var)
        succ = np.asarray(rollout.compiled(env, "success")(s1))
        jax.block_until_ready(dense)
        stats.run_s += time.perf_counter() - t
        d_np = {f: np.asarray(getattr(dense, f)) for f in dense.__dataclass_fields__}
        k_np = {f: np.asarray(getattr(kfs, f)) for f in kfs.__dataclass_fields__}
        tp, tq = jax.vmap(env.tcp_pose)(s0)
        s0_np = {
            "qpos": np.asarray(s0.data.qpos), "qvel": np.asarray(s0.data.qvel),
            "mocap_pos": np.asarray(s0.data.mocap_pos[:, 0]), "mocap_quat": np.asarray(s0.data.mocap_quat[:, 0]),
            "tcp_pos": np.asarray(tp), "tcp_quat": np.asarray(tq),
            "finger_pos": np.asarray(s0.data.qpos[:, env.finger_qpos]),
        }
        rgba_b = np.asarray(jax.vmap(env.geom_rgba)(s0), np.float32)
        batch_eps = []
        for b, i in enumerate(idx):
            stats.attempted += 1
            if not succ[b]:
                continue
            stats.succeeded += 1
            arr = episode_arrays(
                env,
                {k: v[b] for k, v in s0_np.items()},
                {k: v[b] for k, v in d_np.items()},
                {k: v[b] for k, v in k_np.items()},
                True,
                task=task,
                variation=int(var[b]),
                seed=seed,
            )
            arr["image_frames"] = episodes.image_frames(arr["qpos"].shape[0], arr["keyframes"])
            arr["geom_rgba"] = rgba_b[b]
            batch_eps.append((i, arr))
        t = time.perf_counter()
        if batch_eps:
            all_q = np.concatenate([a["qpos"][a["image_frames"]] for _, a in batch_eps])
            all_c = np.concatenate([np.repeat(a["geom_rgba"][None], len(a["image_frames"]), 0) for _, a in batch_eps])
            rgb, depth, seg = _render_frames(env, all_q, all_c, rig, height, width, render_chunk, cache)
            off = 0
            for i, arr in batch_eps:
                m = len(arr["image_frames"])
                arr["rgb"] = rgb[off : off + m]
                arr["depth"] = episodes.encode_depth(depth[off : off + m])
                if store_seg:
                    arr["seg"] = seg[off : off + m].astype(np.int16)
                off += m
                arr["rig"] = np.asarray(views)
                arr["K"] = np.asarray(rig.K)
                arr["cam2world"] = np.asarray(rig.cam2world)
                arr["camera_names"] = np.asarray(names)
                path = os.path.join(task_dir, f"episode_{seed}_{i:05d}.npz")
                episodes.write_atomic(path, arr)
                stats.saved.append(path)
        stats.run_s += time.perf_counter() - t
        bar.update(len(idx))
        bar.set_postfix(success=f"{stats.succeeded}/{stats.attempted}")
    bar.close()
    rc = cache.get("render_compile_s", 0.0)  # compiled inside the first batch's timed region
    stats.compile_s += rc
    stats.run_s -= rc
    return stats
