"""How well a trained policy reproduces the labels of keyframe transitions (open loop, no SE(3) augmentation).

``keyframe_fit(agent)`` runs the agent on the observation of every training transition of its run (the same table
the trainer samples); ``keyframe_fit(agent, data=PolicyDataConfig(root=...))`` on the transitions of other episodes
(held-out layouts). Per transition the decoded action is compared with the label:

  trans   argmax voxel within 1 voxel of the label on every axis;
  rot     all three Euler bins within +-1 bin (circular);
  both    trans and rot together (the learning criterion: >= 80% of training keyframes);
  grip    gripper open/closed equal;
  p_trans the mean probability the translation heatmap gives the label voxel (its prior is 1 / D^3);
  prior_rot  the fraction a constant prediction of the most common rotation label would get (the label prior:
             on the tasks with a per-episode object yaw, every episode's keyframes share one rotation label, so a
             head that has learned nothing but the prior scores about 1 / episodes here).
``chain_both`` is 'both' over the keyframe chain only (o_0 -> kf_1 -> ..., the transitions a closed loop sees, without
the demo-augmentation starts); ``per_transition=True`` adds one row per transition with its errors per rotation axis
(``python -m experiments.fit --per-keyframe`` tabulates them per keyframe of the chain).
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax.policy import data as data_lib
from gem3d_jax.policy import labels as lab

__all__ = ["keyframe_fit", "transition_observations"]


def keyframe_fit(agent, data=None, batch_size: int = 128, per_transition: bool = False) -> dict:
    """agent: ``policy.agent.Agent``; data: a ``PolicyDataConfig`` (default: the agent's training data).

    Returns dict(step, n, n_chain, trans, rot, both, grip, p_trans, prior_rot, chain_both) (fractions in [0, 1];
    ``chain_both``: 'both' over the keyframe-chain transitions only); with ``per_transition`` also ``rows``, one
    dict per transition (task, episode, obs_frame, target_frame, time, trans_err (voxels, max over axes), rot_err
    (bins, max over the three Euler axes), rot_err_axes (bins per axis), grip_ok, chain).
    """
    cfg = agent.cfg
    data = agent.run.data if data is None else data
    table = data_lib.load_transitions(data, agent.tokenizer)
    dev = table.device_arrays()
    n = table.num_transitions
    get = jax.jit(lambda i: data_lib.make_batch(dev, i, with_next=False))
    bounds = cfg.bounds_array
    preds, trues, p_lab = [], [], []
    for s in range(0, n, batch_size):
        ids = jnp.arange(s, min(n, s + batch_size))
        b = get(ids)
        obs = transition_observations(dev, ids, b)
        true = lab.encode_action(b["action_pos"], b["action_quat"], b["action_grip"], b["action_coll"], bounds, cfg.D,
                                 cfg.rot_res_deg)
        if cfg.action_head == "discrete":
            out = agent.logits(obs)
            pred = lab.logits_to_labels(out)
            flat = out["trans"].reshape(out["trans"].shape[0], -1)
            p = jax.nn.softmax(flat, axis=-1)
            p_lab.append(np.asarray(jnp.take_along_axis(p, lab.flat_voxel_index(true.trans_idx, cfg.D)[:, None], 1)[:, 0]))
        else:
            act = agent.act(obs)
            pred = lab.encode_action(act.pos, act.quat, act.gripper_open, act.ignore_collisions, bounds, cfg.D,
                                     cfg.rot_res_deg)
        preds.append(pred)
        trues.append(true)
    cat = lambda xs, k: np.concatenate([np.asarray(getattr(x, k)) for x in xs])  # noqa: E731
    p_t, t_t = cat(preds, "trans_idx"), cat(trues, "trans_idx")
    p_r, t_r = cat(preds, "rot_bins"), cat(trues, "rot_bins")
    t_err = np.max(np.abs(p_t - t_t), axis=-1)
    r_err_axes = np.asarray(lab.rot_bin_distance(p_r, t_r, cfg.rot_bins))  # (n, 3) bins, per Euler axis
    r_err = np.max(r_err_axes, axis=-1)
    t_ok, r_ok = t_err <= 1, r_err <= 1
    g_ok = cat(preds, "grip") == cat(trues, "grip")
    mode = collections.Counter(map(tuple, t_r.tolist())).most_common(1)[0][0]
    prior = np.all(np.asarray(lab.rot_bin_distance(np.broadcast_to(np.asarray(mode), t_r.shape), t_r,
                                                   cfg.rot_bins)) <= 1, axis=-1)
    chain = np.asarray([bool(i["chain"]) for i in table.info])
    both = t_ok & r_ok
    out = dict(step=int(agent.step), n=int(n), n_chain=int(chain.sum()), trans=float(t_ok.mean()),
               rot=float(r_ok.mean()), both=float(both.mean()), grip=float(g_ok.mean()),
               p_trans=float(np.concatenate(p_lab).mean()) if p_lab else float("nan"),
               prior_rot=float(prior.mean()), chain_both=float(both[chain].mean()) if chain.any() else float("nan"))
    if per_transition:
        out["rows"] = [dict(task=i["task"], episode=i["episode"], obs_frame=i["obs_frame"],
                            target_frame=i["target_frame"], time=i["time"], trans_err=int(te), rot_err=int(re),
                            rot_err_axes=[int(x) for x in ra], grip_ok=bool(go), chain=bool(i["chain"]))
                       for i, te, re, ra, go in zip(table.info, t_err, r_err, r_err_axes, g_ok)]
    return out


def transition_observations(dev: dict, ids: jax.Array, batch: dict) -> dict:
    """The agent's observation dict of transitions ``ids`` of a ``TransitionTable.device_arrays()`` (rgb and the
    language from ``batch = data.make_batch(dev, ids)``; depth decoded from its stored 0.1 mm steps)."""
    from envs.episodes import DEPTH_SCALE

    fi = dev["trans"]["obs"][ids]
    return {"rgb": batch["rgb"], "depth": dev["frames"]["depth"][fi].astype(jnp.float32) * DEPTH_SCALE,
            "K": dev["frames"]["K"][fi], "cam2world": dev["frames"]["cam2world"][fi], "proprio": batch["proprio"],
            "lang_ids": batch["lang_ids"], "lang_mask": batch["lang_mask"]}
