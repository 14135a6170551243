"""Closed-loop, view-shift evaluation (paper §4.1, Tables 1-3): many episodes in one vmapped rollout.

Each episode: reset with a variation (spread evenly), render the policy camera (the train view, or the front view
rotated about the robot base by an azimuth sampled per episode with a fixed seed, ``envs.cameras``; optionally also
raised / lowered and moved along its viewing ray, ``envs.viewshift``), predict a keyframe, execute it with the
controller, repeat up to ``max_keyframes`` times or until success (an episode that succeeds is frozen, as RLBench
terminates it). Success rates come with a 95% Wilson interval.

Episode ``i`` of an evaluation with ``seed`` resets from the env key ``fold_in(key(seed), i)`` with variation
``i % num_variations`` (``episode_keys``, ``episode_variations``): the same rule as the demonstrations
(``envs.collect``), so two sets of episodes share no initial layout when their seeds differ.

Checks (gem3d_jax/inputs.py): ``run_episodes`` refuses bad arguments before anything is compiled (ConfigError
naming the argument: counts >= 1, an image size of ``gem3d_jax.config.IMAGE_SIDE``, a shift level or a finite
azimuth in [-180, 180] degrees, the elevation / distance ranges of ``envs.viewshift``), and stops with InputError
naming the episode and the keyframe when a rendered frame or an action of the agent is not finite.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import cameras, episodes, rollout, viewshift
from gem3d_jax import config as config_lib
from gem3d_jax.errors import ConfigError, InputError
from gem3d_jax.geometry.camera import Rig


@dataclasses.dataclass
class EvalResult:
    task: str
    shift: str
    successes: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,) keyframes used (max_keyframes if never succeeded)
    azimuths: np.ndarray  # (N,) degrees
    variations: np.ndarray  # (N,)
    frames: np.ndarray | None = None  # (n_show, K+1, H, W, 3) uint8 policy-camera frames of a few episodes
    actions: np.ndarray | None = None  # (N, K, 3) executed keyframe positions
    elevation_deg: float = 0.0  # elevation shift of every episode's camera (envs.viewshift)
    distance_m: float = 0.0  # distance shift of every episode's camera (envs.viewshift)
    diverged: np.ndarray | None = None  # (N,) bool: the physics went non-finite (counted as a failure, then frozen)

    @property
    def rate(self) -> float:
        return float(np.mean(self.successes)) if len(self.successes) else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(int(np.sum(self.successes)), len(self.successes))


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def episode_rigs(shift: str | float, n: int, height: int, width: int, seed: int, *, elevation_deg: float = 0.0,
                 distance_m: float = 0.0) -> tuple[Rig, np.ndarray]:
    """Per-episode front rigs: K (n,1,3,3), cam2world (n,1,4,4), and their azimuths (n,) in degrees.

    ``shift``: 'none' | 'moderate' | 'large' (azimuths sampled with ``seed``) or a number (one exact azimuth for
    all). ``elevation_deg`` / ``distance_m``: the same elevation and distance shift for every episode
    (``envs.viewshift``; 0 = the paper's azimuth-only shift, built by ``envs.cameras``)."""
    if isinstance(shift, (int, float)) and not isinstance(shift, bool):
        az = np.full(n, float(shift))
    else:
        az = cameras.sample_shift_azimuths(np.random.default_rng(seed), str(shift), n)
    if elevation_deg == 0.0 and distance_m == 0.0:
        return cameras.shifted_front_rigs(az, height, width), az
    return viewshift.shifted_rigs(az, height, width, elevation_deg=elevation_deg, distance_m=distance_m), az


def check_arguments(*, num_episodes, height, width, max_keyframes, batch_size, seed, shift, elevation_deg=0.0,
                    distance_m=0.0) -> None:
    """ConfigError naming the first bad argument of :func:`run_episodes` (nothing is compiled or rendered)."""
    for name, v, dom in (("num_episodes", num_episodes, config_lib.count()), ("max_keyframes", max_keyframes,
                         config_lib.count(1, 100)), ("batch_size", batch_size, config_lib.count()),
                         ("seed", seed, config_lib.SEED)):
        msg = dom.check(v)
        if msg:
            raise ConfigError(name, v, msg)
    config_lib.check_image_size(height, width)
    if isinstance(shift, str):
        if shift not in cameras.SHIFT_LEVELS:
            raise ConfigError("shift", shift, f"must be one of {', '.join(map(repr, cameras.SHIFT_LEVELS))} or an "
                                              "azimuth in degrees")
    elif config_lib.number(-180.0, 180.0).check(shift):
        raise ConfigError("shift", shift, "must be a finite azimuth in [-180, 180] degrees (or a shift level)")
    viewshift.shifted_eye(viewshift.ViewShift(0.0, elevation_deg, distance_m))  # ConfigError naming the field


def episode_keys(seed: int, ids) -> jax.Array:
    """(B,) env keys of episodes ``ids`` (B,) of an evaluation with ``seed``: ``fold_in(key(seed), i)``."""
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(jnp.asarray(ids))


def episode_variations(env, ids) -> jax.Array:
    """(B,) int32 variations of episodes ``ids``: ``i % num_variations`` (spread evenly)."""
    return jnp.asarray(np.asarray(ids) % env.num_variations, jnp.int32)


def _finite_state(s) -> jax.Array:
    """(B,) bool: every position and velocity of each scene is finite."""
    q, v = s.data.qpos, s.data.qvel
    return jnp.all(jnp.isfinite(q), -1) & jnp.all(jnp.isfinite(v), -1)


@jax.jit
def as_stored(rgb: jax.Array, depth: jax.Array) -> tuple[jax.Array, jax.Array]:
    """rgb (..., 3) in [0, 1] and depth (...) metres -> the same at the resolution a demonstration stores them
    (envs/collect.py, envs/episodes.py): rgb in 8 bits, depth in steps of ``episodes.DEPTH_SCALE`` (0.1 mm).

    A policy is trained on stored frames, so the closed loop feeds it the camera's image at that resolution too.
    Without this the float render differs from the stored one by < 0.5 / 255 and < 0.05 mm, and that mattered: at the
    presets' voxel sizes the table top (z = 0) lies on a voxel boundary, so sub-millimetre depth changes move table
    points between two voxel layers, and a tiny policy's gripper logits flipped sign on its own training layouts
    (results/policy_learning.md, "Train / evaluation parity").
    """
    q_rgb = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0) / 255.0
    q_depth = jnp.round(depth / episodes.DEPTH_SCALE) * jnp.float32(episodes.DEPTH_SCALE)
    return q_rgb.astype(rgb.dtype), q_depth.astype(depth.dtype)


@jax.jit  # one program over the state's ~90 leaves (eagerly: one dispatch, and on a cold cache one compile, each)
def _select(done, old, new):
    return jax.tree.map(lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), old, new)


def run_episodes(env, agent, *, task: str, instruction_of, num_episodes: int, shift: str | float = "none",
                 height: int = 64, width: int = 64, max_keyframes: int = 25, seed: int = 1000,
                 batch_size: int = 16, show: int = 0, elevation_deg: float = 0.0,
                 distance_m: float = 0.0) -> EvalResult:
    """Evaluate ``agent`` on ``num_episodes`` episodes of ``env``; ``show`` episodes' frames are kept.

    ``shift`` as in ``episode_rigs`` (the camera's azimuth); ``elevation_deg`` / ``distance_m`` add an elevation /
    distance shift to every episode's camera (``envs.viewshift``)."""
    check_arguments(num_episodes=num_episodes, height=height, width=width, max_keyframes=max_keyframes,
                    batch_size=batch_size, seed=seed, shift=shift, elevation_deg=elevation_deg, distance_m=distance_m)
    # The proprio's time feature is computed by the env here (WorldConfig.episode_length) and by the data pipeline in
    # training (PolicyDataConfig.episode_length): a policy trained with another length would see other times.
    trained_L = getattr(getattr(getattr(agent, "run", None), "data", None), "episode_length", None)
    if trained_L is not None and int(trained_L) != int(env.config.episode_length):
        raise ConfigError("data.episode_length", trained_L, f"is the policy's training value; the env computes the "
                          f"proprio's time with episode_length {env.config.episode_length}: they must be equal")
    reset = rollout.compiled(env, "reset")
    execute = rollout.compiled(env, "execute")
    success = rollout.compiled(env, "success")
    render = rollout.compiled(env, "render_rigs", height=height, width=width)
    proprio = rollout.compiled(env, "proprio")
    rigs_all, az_all = episode_rigs(shift, num_episodes, height, width, seed + 7, elevation_deg=elevation_deg,
                                    distance_m=distance_m)
    succ_all, steps_all, var_all, frames_all, acts_all, div_all = [], [], [], [], [], []
    B = min(batch_size, num_episodes)
    for start in range(0, num_episodes, B):
        ids = np.arange(start, min(start + B, num_episodes))
        n = len(ids)
        pad = np.concatenate([ids, np.repeat(ids[-1:], B - n)])
        keys = episode_keys(seed, pad)
        var = episode_variations(env, pad)
        rigs = jax.tree.map(lambda a: a[pad], rigs_all)
        s = reset(keys, var)
        if hasattr(agent, "begin"):
            agent.begin(s)
        ids_np, mask_np = _lang(agent, [instruction_of(int(v)) for v in np.asarray(var)])
        done = jnp.zeros((B,), bool)
        diverged = jnp.zeros((B,), bool)
        used = np.full(B, max_keyframes)
        frames, acts = [], []
        for k in range(max_keyframes):
            obs = render(s, rigs)
            _check_step(ids, k, "rendered frame", obs.rgb[:n], obs.depth[:n])
            rgb, depth = as_stored(obs.rgb[:, 0], obs.depth[:, 0])
            frames.append(np.asarray(jnp.round(rgb * 255).astype(jnp.uint8))[: min(show, B)])
            o = {"rgb": rgb, "depth": depth, "K": rigs.K[:, 0], "cam2world": rigs.cam2world[:, 0],
                 "proprio": proprio(s, jnp.float32(k)), "lang_ids": ids_np, "lang_mask": mask_np}
            # A trained agent's outputs are committed to its parameters' device, and jit keys its compiled programs
            # on committedness: executing them directly compiled the MJX physics twice more (committed action,
            # then committed state; ~15 s each on 2 CPU cores) beside the collections' uncommitted program. The
            # keyframe (a few numbers per scene) goes in as fresh arrays, so every caller shares one program.
            action = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), agent.act(o, keyframe_index=k))
            _check_step(ids, k, "action of the agent", action.pos[:n], action.quat[:n])
            acts.append(np.asarray(action.pos))
            s_new, _ = execute(s, action)
            # An action can drive MJX's contact solver to a non-finite state (closed fingers pressed into the
            # table, seen with barely trained policies). Such an episode ends there as a failure: its last finite
            # state is kept and reported in ``diverged``, so the batch's other episodes go on unharmed.
            finite = _finite_state(s_new)
            ended = done | diverged
            ok = success(s_new) & finite & ~ended
            diverged = diverged | (~finite & ~ended)
            s = _select(ended | ~finite, s, s_new)
            newly = np.asarray(ok)
            used[newly] = k + 1
            done = done | ok
            if bool(jnp.all(done | diverged)):
                break
        if show:
            last = render(s, rigs)
            last_rgb, _ = as_stored(last.rgb[:, 0], last.depth[:, 0])
            frames.append(np.asarray(jnp.round(last_rgb * 255).astype(jnp.uint8))[: min(show, B)])
            frames_all.append(np.stack(frames, 1))
            show = max(0, show - B)
        succ_all.append(np.asarray(done)[:n])
        div_all.append(np.asarray(diverged)[:n])
        steps_all.append(used[:n])
        var_all.append(np.asarray(var)[:n])
        a = np.stack(acts, 1)[:n]
        if a.shape[1] < max_keyframes:
            a = np.concatenate([a, np.repeat(a[:, -1:], max_keyframes - a.shape[1], 1)], 1)
        acts_all.append(a)
    return EvalResult(
        task=task, shift=str(shift), successes=np.concatenate(succ_all), steps=np.concatenate(steps_all),
        azimuths=np.asarray(az_all), variations=np.concatenate(var_all),
        frames=np.concatenate(frames_all) if frames_all else None, actions=np.concatenate(acts_all),
        elevation_deg=float(elevation_deg), distance_m=float(distance_m), diverged=np.concatenate(div_all),
    )


def _check_step(ids, k: int, what: str, *arrays) -> None:
    """InputError naming the first episode whose ``arrays`` (leading axis = the batch's episodes ``ids``) are not
    finite at keyframe ``k``."""
    for a in arrays:
        bad = ~np.isfinite(np.asarray(a)).reshape(len(ids), -1).all(1)
        if bad.any():
            raise InputError(f"episode {int(ids[np.argmax(bad)])}, keyframe {k}: the {what} is not finite")


def _lang(agent, sentences):
    if hasattr(agent, "encode_instructions"):
        ids, mask = agent.encode_instructions(sentences)
        return jnp.asarray(ids, jnp.int32), jnp.asarray(mask, bool)
    return jnp.zeros((len(sentences), 1), jnp.int32), jnp.ones((len(sentences), 1), bool)


def write_strip(path: str, frames: np.ndarray, title: str = "") -> None:
    """A PNG frame strip: rows = episodes, columns = keyframe steps (policy camera)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, T = frames.shape[:2]
    T = min(T, 10)
    fig, axes = plt.subplots(n, T, figsize=(1.3 * T, 1.3 * n), squeeze=False)
    for i in range(n):
        for t in range(T):
            axes[i, t].imshow(frames[i, t])
            axes[i, t].set_xticks([])
            axes[i, t].set_yticks([])
            if i == 0:
                axes[i, t].set_title(f"k={t}", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
