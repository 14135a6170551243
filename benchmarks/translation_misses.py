"""Where does a meat_on_grill policy's translation go on its keyframe-chain transitions: to the meat the instruction
names, to the other one, or elsewhere? (issue 12's diagnostic; results/policy_learning.md)

    python -m benchmarks.translation_misses CHECKPOINT_DIR DATA_ROOT [EPISODES]
    python -m benchmarks.translation_misses runs/learning/tiny20_peract_noaug/seed0 runs/data_tiny20/front_heldout 10

Per keyframe of the chain (0 = pre-grasp, 1 = grasp, 2 = lift, 3 = above the grill, 4 = place, 5 = retreat): how many
predictions land within 3 cm of the label, the median error, and the share of predictions whose xy lies nearer the
other meat than the named one (the meats' positions at the observation frame, from the stored qpos). At 50% the
policy picks the meat at chance. Read it at keyframes 0-2 only: from the lift on, the named meat is in the hand.
"""

from __future__ import annotations

import collections
import dataclasses
import sys

import numpy as np


def main(argv: list[str]) -> None:
    if len(argv) not in (2, 3):
        raise SystemExit(__doc__)
    import jax.numpy as jnp
    import mujoco

    import envs
    from gem3d_jax.policy import data as data_lib
    from gem3d_jax.policy.agent import Agent
    from gem3d_jax.policy.fit import transition_observations

    agent = Agent.load(argv[0])
    if agent.run.data.tasks != ("meat_on_grill",):
        raise SystemExit(f"{argv[0]} was trained on {agent.run.data.tasks}, this diagnostic reads meat_on_grill only")
    data = dataclasses.replace(agent.run.data, root=argv[1], max_episodes=int(argv[2]) if len(argv) > 2 else 10)
    table = data_lib.load_transitions(data, agent.tokenizer)
    dev = table.device_arrays()
    m = envs.load("meat_on_grill").mj_model
    adr = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)])
           for j in ("chicken_free", "steak_free")]
    chain = np.flatnonzero([bool(i["chain"]) for i in table.info])
    ids = jnp.asarray(chain)
    b = data_lib.make_batch(dev, ids, with_next=False)
    pred = np.asarray(agent.act(transition_observations(dev, ids, b)).pos)
    true = np.asarray(b["action_pos"])
    rows, eps = collections.defaultdict(list), {}
    for j, i in enumerate(chain):
        inf = table.info[i]
        ep = eps.setdefault(inf["episode"], np.load(inf["episode"], allow_pickle=True))
        var = int(ep["variation"])  # 0 chicken, 1 steak (envs/tasks/grill.py)
        q = ep["qpos"][inf["obs_frame"]]
        named, other = q[adr[var]:adr[var] + 3], q[adr[1 - var]:adr[1 - var] + 3]
        k = int(np.searchsorted(ep["keyframes"], inf["target_frame"]))
        rows[k].append((np.linalg.norm(pred[j] - true[j]), np.linalg.norm((pred[j] - named)[:2]),
                        np.linalg.norm((pred[j] - other)[:2])))
    print("| keyframe | n | within 3 cm | median error (cm) | nearer the other meat | of the misses |")
    print("|---|---|---|---|---|---|")
    for k in sorted(rows):
        a = np.asarray(rows[k])
        ok, other = a[:, 0] <= 0.03, a[:, 2] < a[:, 1]
        miss = f"{other[~ok].mean():.0%}" if (~ok).any() else "-"
        print(f"| {k} | {len(a)} | {ok.mean():.0%} | {100 * np.median(a[:, 0]):.1f} | {other.mean():.0%} | {miss} |")


if __name__ == "__main__":
    main(sys.argv[1:])
