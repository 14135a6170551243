"""Agents that map batched observations to keyframe actions: the trained policy, the oracle and a random one.

Every agent is called as ``agent.act(obs) -> KeyframeAction`` (batched over scenes), where ``obs`` is a dict with
rgb (B,H,W,3) in [0,1], depth (B,H,W) metres, K (B,3,3), cam2world (B,4,4), proprio (B,4) and
lang_ids / lang_mask (B,L) (``agent.encode_instructions``). Evaluation (gem3d_jax/evaluation.py) is written
against this interface only.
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
from gem3d_jax import state_io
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
        from gem3d_jax.policy.config import PolicyRun
        from gem3d_jax.policy import train as train_lib

        d = ckpt_lib.read_config_dict(workdir)
        if d is None:
            raise FileNotFoundError(f"{workdir} holds no config.json: not a policy run directory")
        run = config_lib.from_dict(PolicyRun, d)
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
                raise FileNotFoundError(f"no checkpoint under {workdir}/ckpt")
            s = steps[-1] if step is None else step
            if s not in steps:
                raise ValueError(f"{workdir} has checkpoints at steps {steps}, not {s}")
            state = state_io.restore_tree(ck, state, s)
        return cls(run, graphdef, state.params, state.rest, tok, s)

    @staticmethod
    def checkpoint_steps(workdir: str) -> list[int]:
        with ckpt_lib.Checkpointer(workdir) as ck:
            return ck.all_steps()

    def encode_instructions(self, sentences: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        return self.tokenizer.encode_batch(list(sentences))

    def act(self, obs: dict, **_) -> KeyframeAction:
        return self._act(self._state, obs)

    def logits(self, obs: dict) -> dict:
        """The discrete heads' logits for a batch of observations (as ``act``): trans (B, D, D, D), rot (B, 3, R),
        grip (B, 2), coll (B, 2)."""
        return self._logits(self._state, obs)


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
