"""The inference core of the policy agent: one observation -> one keyframe action, a pure (vmappable) function.

``act(graphdef, state, obs, cfg)`` merges the model, runs it deterministically (no dropout, no augmentation, no
teacher) on a batch of one and decodes by argmax (PerAct): translation = centre of the arg-max voxel, rotation = the
arg-max Euler bin of each axis -> quaternion (w >= 0), gripper / collision = arg-max of their 2 logits. With
``action_head='l2'`` it decodes the regression vector instead.

Many scenes at once: ``jax.vmap(functools.partial(act, graphdef, cfg=cfg), in_axes=(None, 0))(state, obs_batch)``,
or :func:`make_act_fn`, which returns that function already jitted. The lead's ``Agent.load`` wraps this.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax.policy import labels as lab
from gem3d_jax.policy.model import PolicyConfig

__all__ = ["OBS_KEYS", "act", "forward", "make_act_fn"]

# key -> shape for ONE scene (vmap adds the scene axis).
OBS_KEYS = {
    "rgb": ("H", "W", 3),        # float32 in [0, 1]
    "points": ("H", "W", 3),     # world metres
    "valid": ("H", "W"),         # bool
    "proprio": (4,),             # [gripper_open, finger_l, finger_r, time]
    "lang_ids": ("L",),          # int32 token ids (Tokenizer.encode)
    "lang_mask": ("L",),         # bool
}


def forward(graphdef: nnx.GraphDef, state: Any, obs: Mapping[str, jax.Array]):
    """One scene's observation -> the model's raw outputs (``PolicyOutputs`` with a batch axis of 1), deterministic
    (no dropout). graphdef, state, obs: as :func:`act`."""
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise KeyError(f"obs is missing {missing} (needs {list(OBS_KEYS)})")
    states = tuple(state) if isinstance(state, (tuple, list)) else (state,)
    model = nnx.merge(graphdef, *states)
    one = {k: jnp.asarray(obs[k])[None] for k in OBS_KEYS}
    return model(one["rgb"], one["points"], one["valid"].astype(bool), one["proprio"].astype(jnp.float32),
                 one["lang_ids"].astype(jnp.int32), one["lang_mask"].astype(bool), key=None)


def act(graphdef: nnx.GraphDef, state: Any, obs: Mapping[str, jax.Array],
        cfg: PolicyConfig) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """One scene's observation -> (pos (3,) world metres, quat (4,) wxyz unit w >= 0, gripper_open () bool,
    ignore_collisions () bool).

    graphdef, state: from ``nnx.split(model)``, or state = (params, rest) as in the TrainState.
    obs: dict with the keys and per-scene shapes of ``OBS_KEYS``.
    """
    out = forward(graphdef, state, obs)
    if cfg.action_head == "discrete":
        pos, quat, grip, coll = lab.decode_logits(out, cfg.bounds_array, cfg.rot_res_deg)
    else:
        pos, quat, grip, coll = lab.decode_l2(out.l2, cfg.bounds_array)
    return pos[0], quat[0], grip[0], coll[0]


def make_act_fn(graphdef: nnx.GraphDef, cfg: PolicyConfig, *, batched: bool = True) -> Callable:
    """Jitted ``f(state, obs) -> (pos, quat, gripper_open, ignore_collisions)``; vmapped over a leading scene axis
    of ``obs`` when ``batched`` (state shared)."""
    f = functools.partial(act, graphdef, cfg=cfg)
    if batched:
        f = jax.vmap(f, in_axes=(None, 0))
    return jax.jit(f)
