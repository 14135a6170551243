"""Run directories written before the configs moved into the library (tests/fixtures/old_runs, commit bfa1fec) still
load: their config.json files read into today's schemas (fields added since take their defaults), the pretraining
export and the policy's orbax checkpoint restore into today's models, and the restored policy acts."""

from __future__ import annotations

import os

import numpy as np
import pytest

FIX = os.path.join(os.path.dirname(__file__), "fixtures", "old_runs")


def test_old_config_json_files_read_into_todays_schemas():
    from gem3d_jax import checkpoint as ckpt_lib
    from gem3d_jax import config as config_lib
    from gem3d_jax.policy.config import PolicyConfig, PolicyRun
    from gem3d_jax.pretrain.config import PretrainRun

    pol = config_lib.from_dict(PolicyRun, ckpt_lib.read_config_dict(os.path.join(FIX, "policy")))
    pre = config_lib.from_dict(PretrainRun, ckpt_lib.read_config_dict(os.path.join(FIX, "pretrain")))
    assert pol.policy.D == pre.model.extractor.D == 32
    assert pol.policy.num_latents == 8 and pol.policy.distill == "multi_step"
    # a field added after bfa1fec takes its default
    assert pol.policy.head_norm == PolicyConfig().head_norm
    # resuming such a directory compares it with the defaults filled in: no spurious mismatch
    ckpt_lib.check_config(os.path.join(FIX, "policy"), pol, ignore=("workdir",))
    # the CPU compile level may change on resume (the small preset turned it off); other train fields may not
    import dataclasses

    flipped = dataclasses.replace(pol, train=dataclasses.replace(pol.train, fast_compile=not pol.train.fast_compile))
    ckpt_lib.check_config(os.path.join(FIX, "policy"), flipped, ignore=ckpt_lib.RESUME_IGNORE)
    with pytest.raises(ckpt_lib.ConfigMismatchError, match="train.fast_compile"):
        ckpt_lib.check_config(os.path.join(FIX, "policy"), flipped, ignore=("workdir",))
    # so may the head's convolution path (the same function), but not the head itself
    other = dataclasses.replace(pol, policy=pol.policy.replace(conv_impl="s2b"))
    ckpt_lib.check_config(os.path.join(FIX, "policy"), other, ignore=ckpt_lib.RESUME_IGNORE)
    with pytest.raises(ckpt_lib.ConfigMismatchError, match="policy.rot_crop"):
        ckpt_lib.check_config(os.path.join(FIX, "policy"), dataclasses.replace(pol, policy=pol.policy.replace(
            rot_crop=1)), ignore=ckpt_lib.RESUME_IGNORE)


def test_old_pretraining_export_restores_and_runs():
    import jax
    import jax.numpy as jnp

    from gem3d_jax.pretrain.train import restore_model

    run, model = restore_model(os.path.join(FIX, "pretrain"))
    D = run.model.extractor.D
    pts = jax.random.uniform(jax.random.key(0), (1, 16, 16, 3), minval=-0.2, maxval=0.3)
    F, aux = model.extractor(jnp.full((1, 16, 16, 3), 0.5), pts, jnp.ones((1, 16, 16), bool))
    assert F.shape == (1, D, D, D, run.model.extractor.feat_dim) and bool(jnp.all(jnp.isfinite(F)))


def test_old_policy_checkpoint_restores_and_acts():
    import jax.numpy as jnp

    from envs import cameras
    from gem3d_jax.policy.agent import Agent

    agent = Agent.load(os.path.join(FIX, "policy"))
    assert agent.step == 2
    rig = cameras.front_rig(32, 32)
    ids, mask = agent.encode_instructions(["put the chicken on the grill"])
    obs = {"rgb": jnp.full((1, 32, 32, 3), 0.5), "depth": jnp.full((1, 32, 32), 1.0), "K": jnp.asarray(rig.K[:1]),
           "cam2world": jnp.asarray(rig.cam2world[:1]), "proprio": jnp.asarray([[1.0, 0.04, 0.04, 1.0]]),
           "lang_ids": jnp.asarray(ids), "lang_mask": jnp.asarray(mask)}
    a = agent.act(obs)
    lo, hi = agent.cfg.bounds_array
    assert np.all(np.asarray(a.pos) >= lo - 1e-6) and np.all(np.asarray(a.pos) <= hi + 1e-6)
    assert np.allclose(np.linalg.norm(np.asarray(a.quat), axis=-1), 1.0, atol=1e-5)
