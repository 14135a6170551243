"""Agents that map batched observations to keyframe actions: the trained policy, the oracle, a random one, and the
mixed one (a policy with some action parts from the oracle: the diagnostic of which head fails).

Every agent is called as ``agent.act(obs) -> KeyframeAction`` (batched over scenes), where ``obs`` is a dict with
rgb (B,H,W,3) in [0,1], depth (B,H,W) metres, K (B,3,3), cam2world (B,4,4), proprio (B,4) and
lang_ids / lang_mask (B,L) (``agent.encode_instructions``). Evaluation (gem3d_jax/evaluation.py) is written
against this interface only. ``Agent.act`` / ``Agent.logits`` check a concrete observation first (:func:`check_obs`;
InputError naming the key and the frame); a traced one (inside a caller's jit) is not checked.
"""

from __future__ import annotations

import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from envs.world import KeyframeAction
from gem3d_jax import checkpoint as ckpt_lib
from gem3d_jax import config as config_lib
from gem3d_jax import geometry as geo
from gem3d_jax import inputs, rundir, state_io
from gem3d_jax.errors import InputError, MissingDataError
from gem3d_jax.policy import agent_core
from gem3d_jax.policy import labels as lab
from gem3d_jax.policy import train_step as ts_lib
from gem3d_jax.policy.language import Tokenizer


class Agent:
    """A trained policy. ``Agent.load(workdir, step=None)`` restores a checkpoint (default: the latest)."""

    def __init__(self, run, graphdef, params, rest, tokenizer: Tokenizer, step: int):
        self.run = run
        self.cfg = run.policy
        self.tokenizer = tokenizer
        self.step = step
        self._state = (params, rest)
        core = agent_core.make_act_fn(graphdef, self.cfg, batched=True)

        @jax.jit
        def act(state, obs):
            pts, valid = jax.vmap(geo.backproject)(obs["depth"], obs["K"], obs["cam2world"])
            o = {"rgb": obs["rgb"], "points": pts, "valid": valid, "proprio": obs["proprio"],
                 "lang_ids": obs["lang_ids"], "lang_mask": obs["lang_mask"]}
            pos, quat, grip, coll = core(state, o)
            return KeyframeAction(pos=pos, quat=quat, gripper_open=grip, ignore_collisions=coll)

        self._act = act

        @jax.jit
        def logits(state, obs):
            pts, valid = jax.vmap(geo.backproject)(obs["depth"], obs["K"], obs["cam2world"])
            o = {"rgb": obs["rgb"], "points": pts, "valid": valid, "proprio": obs["proprio"],
                 "lang_ids": obs["lang_ids"], "lang_mask": obs["lang_mask"]}
            out = jax.vmap(lambda x: agent_core.forward(graphdef, state, x), in_axes=0)(o)
            return {k: getattr(out, k)[:, 0] for k in ("trans", "rot", "grip", "coll")}

        self._logits = logits

    @classmethod
    def load(cls, workdir: str, step: int | None = None) -> "Agent":
        from gem3d_jax.policy import train as train_lib

        run = rundir.read_run(workdir, "policy")  # DataError for a directory of another kind
        for name in ("tokenizer.json",) + (("teacher.json",) if run.policy.distill == "pretrain_finetune" else ()):
            if not os.path.exists(os.path.join(workdir, name)):
                raise MissingDataError(f"{workdir}: policy run without {name} (it was not written by training)")
        if not os.path.isdir(os.path.join(workdir, "ckpt")):
            raise MissingDataError(f"{workdir}: no checkpoint (no ckpt/ folder): its training has not saved yet")
        with open(os.path.join(workdir, "tokenizer.json")) as f:
            tok = Tokenizer.from_dict(json.load(f))
        extractor = None
        if run.policy.distill == "pretrain_finetune":
            # the structure of the fine-tuned extractor comes from the teacher's config; its weights from our ckpt
            from gem3d_jax.pretrain.config import PretrainRun
            from gem3d_jax.pretrain.train import build_model

            with open(os.path.join(workdir, "teacher.json")) as f:
                t_run = config_lib.from_dict(PretrainRun, json.load(f)["config"])
            extractor = build_model(t_run).extractor
        model = train_lib.build_policy(run, extractor)
        graphdef, state = ts_lib.init_train_state(model, run.policy)
        with ckpt_lib.Checkpointer(workdir) as ck:
            steps = ck.all_steps()
            if not steps:
                raise MissingDataError(f"no checkpoint under {workdir}/ckpt")
            s = steps[-1] if step is None else step
            if s not in steps:
                raise MissingDataError(f"{workdir} has checkpoints at steps {steps}, not {s}")
            state = state_io.restore_tree(ck, state, s)
        return cls(run, graphdef, state.params, state.rest, tok, s)

    @staticmethod
    def checkpoint_steps(workdir: str) -> list[int]:
        with ckpt_lib.Checkpointer(workdir) as ck:
            return ck.all_steps()

    def encode_instructions(self, sentences: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        return self.tokenizer.encode_batch(list(sentences))

    def act(self, obs: dict, **_) -> KeyframeAction:
        check_obs(obs, self.cfg)
        return self._act(self._state, obs)

    def logits(self, obs: dict) -> dict:
        """The discrete heads' logits for a batch of observations (as ``act``): trans (B, D, D, D), rot (B, 3, R),
        grip (B, 2), coll (B, 2)."""
        check_obs(obs, self.cfg)
        return self._logits(self._state, obs)


OBS_SHAPES = {"rgb": ("B", "H", "W", 3), "depth": ("B", "H", "W"), "K": ("B", 3, 3), "cam2world": ("B", 4, 4),
              "proprio": ("B", "P"), "lang_ids": ("B", "L"), "lang_mask": ("B", "L")}


def check_obs(obs: dict, cfg) -> None:
    """InputError naming the key (and the frame) of a bad observation: a missing key, a shape outside
    ``OBS_SHAPES`` (P = cfg.proprio_dim), non-finite values, rgb outside [0, 1], negative depth, integer lang_ids,
    or a frame whose rig is not a valid pinhole camera. Only shapes are checked when a value is traced."""
    missing = [k for k in OBS_SHAPES if k not in obs]
    if missing:
        raise InputError(f"observation is missing {missing} (an observation has {sorted(OBS_SHAPES)})")
    sizes: dict = {"P": cfg.proprio_dim}
    for k, shape in OBS_SHAPES.items():
        got = tuple(np.shape(obs[k]))
        ok = len(got) == len(shape)
        for sym, n in zip(shape, got):
            ok = ok and (n == sym if isinstance(sym, int) else sizes.setdefault(sym, n) == n)
        if not ok:
            raise InputError(f"observation[{k!r}] must have shape {shape} (B frames), got {got} "
                             f"(other keys give {sizes})")
    if not inputs.is_concrete(*obs.values()):
        return
    inputs.check_unit_interval("observation['rgb']", obs["rgb"])
    depth = inputs.check_finite("observation['depth']", obs["depth"])
    if (depth < 0).any():
        i = inputs.first_bad(depth < 0)
        raise InputError(f"observation['depth'] must be >= 0 metres (0 = no hit); frame {i[0]} is {depth[tuple(i)]}")
    inputs.check_finite("observation['proprio']", obs["proprio"])
    if not np.issubdtype(np.asarray(obs["lang_ids"]).dtype, np.integer):
        raise InputError(f"observation['lang_ids'] must be integer token ids, got {np.asarray(obs['lang_ids']).dtype}")
    K, c2w = np.asarray(obs["K"], np.float64), np.asarray(obs["cam2world"], np.float64)
    for b in range(K.shape[0]):
        try:
            geo.validate_rig(K[b:b + 1], c2w[b:b + 1])
        except ValueError as e:
            raise InputError(f"observation frame {b}: bad camera (K / cam2world): {e}") from None


class OracleAgent:
    """Replays the scripted expert's keyframes through the policy's discrete action space.

    Each expert keyframe (computed from the state at reset) is encoded into the policy's labels (voxel index at
    D, 5-degree Euler bins, gripper, collision flag) and decoded back (voxel centre, bin centres), then executed by
    the same controller. If the discrete action space can express the tasks, it keeps the expert's success.
    """

    def __init__(self, env, bounds, D: int, rot_res_deg: int = 5):
        self.env, self.bounds, self.D, self.rot_res = env, jnp.asarray(bounds), int(D), int(rot_res_deg)
        self._kfs = None

        def quantise(kf: KeyframeAction) -> KeyframeAction:
            labels = lab.encode_action(kf.pos, kf.quat, kf.gripper_open, kf.ignore_collisions, self.bounds, self.D,
                                       self.rot_res)
            pos, quat, grip, coll = lab.decode_action(labels, self.bounds, self.D, self.rot_res)
            return KeyframeAction(pos=pos, quat=quat, gripper_open=grip, ignore_collisions=coll)

        self._quantise = jax.jit(jax.vmap(jax.vmap(quantise)))
        self._expert = jax.jit(jax.vmap(env.expert_keyframes))

    def begin(self, states) -> None:
        self._kfs = self._quantise(self._expert(states))  # (B, K, ...)

    def act(self, obs: dict, *, keyframe_index: int, **_) -> KeyframeAction:
        K = jax.tree.leaves(self._kfs)[0].shape[1]
        k = min(keyframe_index, K - 1)
        return jax.tree.map(lambda x: x[:, k], self._kfs)


MIXABLE_PARTS = {"trans": "pos", "rot": "quat", "grip": "gripper_open", "coll": "ignore_collisions"}


class MixedAgent:
    """A trained policy whose chosen action parts come from the oracle instead: a diagnostic of which head's errors
    fail the episodes. ``parts`` is a subset of ``MIXABLE_PARTS`` (trans = the position, rot = the orientation,
    grip = the gripper's open flag, coll = the collision flag).

    The oracle's part is its keyframe of the same index (the expert's plan from the state at reset, quantised at the
    policy's D): where the policy repeats or skips a step of the task the two fall out of step, which is part of
    what such an episode measures. With every part replaced it is the oracle; with none, the policy.
    """

    def __init__(self, policy: Agent, oracle: OracleAgent, parts: Sequence[str]):
        bad = [p for p in parts if p not in MIXABLE_PARTS]
        if bad or not parts:
            raise ValueError(f"oracle parts must be a non-empty subset of {sorted(MIXABLE_PARTS)}, got {list(parts)}")
        if oracle.D != policy.cfg.D or not np.allclose(np.asarray(oracle.bounds), policy.cfg.bounds_array, atol=1e-6):
            raise ValueError(f"the oracle quantises at D={oracle.D} in bounds {np.asarray(oracle.bounds).tolist()}, the "
                             f"policy at D={policy.cfg.D} in {policy.cfg.bounds_array.tolist()}: they must match")
        self.policy, self.oracle, self.parts = policy, oracle, tuple(parts)
        self.step = policy.step

    def encode_instructions(self, sentences: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        return self.policy.encode_instructions(sentences)

    def begin(self, states) -> None:
        self.oracle.begin(states)

    def act(self, obs: dict, *, keyframe_index: int, **_) -> KeyframeAction:
        mine = self.policy.act(obs)
        theirs = self.oracle.act(obs, keyframe_index=keyframe_index)
        return mine.replace(**{MIXABLE_PARTS[p]: getattr(theirs, MIXABLE_PARTS[p]) for p in self.parts})


class RandomAgent:
    """Uniform random keyframes in the discrete action space (voxel, Euler bins, gripper, collision)."""

    def __init__(self, bounds, D: int, seed: int = 0, rot_res_deg: int = 5):
        self.bounds, self.D, self.rot_res = jnp.asarray(bounds), int(D), int(rot_res_deg)
        self.key = jax.random.key(seed)

        def sample(key, n):
            k1, k2, k3, k4 = jax.random.split(key, 4)
            labels = lab.ActionLabels(
                trans_idx=jax.random.randint(k1, (n, 3), 0, self.D),
                rot_bins=jax.random.randint(k2, (n, 3), 0, 360 // self.rot_res),
                grip=jax.random.randint(k3, (n,), 0, 2),
                coll=jax.random.randint(k4, (n,), 0, 2),
            )
            dec = jax.vmap(lambda l: lab.decode_action(l, self.bounds, self.D, self.rot_res))(labels)
            return KeyframeAction(pos=dec[0], quat=dec[1], gripper_open=dec[2], ignore_collisions=dec[3])

        self._sample = jax.jit(sample, static_argnums=1)

    def act(self, obs: dict, *, keyframe_index: int, **_) -> KeyframeAction:
        n = obs["proprio"].shape[0]
        return self._sample(jax.random.fold_in(self.key, keyframe_index), n)
