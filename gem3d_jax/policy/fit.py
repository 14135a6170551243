"""How well a trained policy reproduces the labels of its own training keyframes (issue #6's learning check).

``training_fit(agent)`` runs the agent on the observation of every training transition of its run (the same table
the trainer samples, no SE(3) augmentation) and compares the decoded action with the label:

  trans   argmax voxel within 1 voxel of the label on every axis;
  rot     all three Euler bins within +-1 bin (circular);
  both    trans and rot together (the issue's criterion: >= 80% of training keyframes);
  grip    gripper open/closed equal;
  prior_rot  the fraction a constant prediction of the most common rotation label would get (the label prior:
             on the tasks with a per-episode object yaw, every episode's keyframes share one rotation label, so a
             head that has learned nothing but the prior scores about 1 / episodes here).
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax.policy import data as data_lib
from gem3d_jax.policy import labels as lab

__all__ = ["training_fit"]


def training_fit(agent, batch_size: int = 128) -> dict:
    """agent: ``policy.agent.Agent``. Returns dict(n, trans, rot, both, grip, prior_rot, step) (fractions in [0, 1])."""
    from envs.episodes import DEPTH_SCALE

    cfg = agent.cfg
    table = data_lib.load_transitions(agent.run.data, agent.tokenizer)
    dev = table.device_arrays()
    n = table.num_transitions
    get = jax.jit(lambda i: data_lib.make_batch(dev, i, with_next=False))
    preds, trues = [], []
    for s in range(0, n, batch_size):
        ids = jnp.arange(s, min(n, s + batch_size))
        b = get(ids)
        fi = dev["trans"]["obs"][ids]
        obs = {"rgb": b["rgb"], "depth": dev["frames"]["depth"][fi].astype(jnp.float32) * DEPTH_SCALE,
               "K": dev["frames"]["K"][fi], "cam2world": dev["frames"]["cam2world"][fi], "proprio": b["proprio"],
               "lang_ids": b["lang_ids"], "lang_mask": b["lang_mask"]}
        act = agent.act(obs)
        bounds = cfg.bounds_array
        preds.append(lab.encode_action(act.pos, act.quat, act.gripper_open, act.ignore_collisions, bounds, cfg.D,
                                       cfg.rot_res_deg))
        trues.append(lab.encode_action(b["action_pos"], b["action_quat"], b["action_grip"], b["action_coll"], bounds,
                                       cfg.D, cfg.rot_res_deg))
    cat = lambda xs, k: np.concatenate([np.asarray(getattr(x, k)) for x in xs])  # noqa: E731
    p_t, t_t = cat(preds, "trans_idx"), cat(trues, "trans_idx")
    p_r, t_r = cat(preds, "rot_bins"), cat(trues, "rot_bins")
    t_ok = np.all(np.abs(p_t - t_t) <= 1, axis=-1)
    r_ok = np.all(np.asarray(lab.rot_bin_distance(p_r, t_r, cfg.rot_bins)) <= 1, axis=-1)
    mode = collections.Counter(map(tuple, t_r.tolist())).most_common(1)[0][0]
    prior = np.all(np.asarray(lab.rot_bin_distance(np.broadcast_to(np.asarray(mode), t_r.shape), t_r,
                                                   cfg.rot_bins)) <= 1, axis=-1)
    return dict(step=int(agent.step), n=int(n), trans=float(t_ok.mean()), rot=float(r_ok.mean()),
                both=float((t_ok & r_ok).mean()), grip=float(np.mean(cat(preds, "grip") == cat(trues, "grip"))),
                prior_rot=float(prior.mean()))
