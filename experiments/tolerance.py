"""How precise must an action be? The scripted expert's success when its keyframes are perturbed.

A policy's action is a voxel (translation) and three 5-degree bins (rotation); the issue of turn_tap's low success is
that its policies do not read the handle bar's yaw (results/policy_small.md: under the yaw augmentation the fit of
turn_tap's yaw stays at its label prior). This measures what such an error costs in closed loop, with the policy
taken out: every keyframe of an expert episode is moved by the same error, as a policy that misreads the object's
pose once would move all of them:

  yaw error delta (degrees): each keyframe's orientation turned about the world z axis by s * delta, s = +-1 drawn
                             per episode (the grasp, the turn and the retreat keep their relative angles);
  translation error r (cm):  each keyframe's position moved by r in the table plane, in a direction drawn per episode.

Rows: task x error, success over ``--episodes`` seeded episodes (the same layouts for every error; keys and
variations as ``experiments.expert_success.episode_keys``) with its 95% Wilson interval. Physics is compiled once per scene; the
errors change only the keyframes' values. Writes ``<out>.md`` (table, command, device, date) and ``<out>.csv``.

    python -m experiments.tolerance --tasks turn_tap,meat_on_grill,phone_on_base --episodes 48
    python -m experiments.tolerance --tasks turn_tap --yaw-deg 0,10,20 --trans-cm 0 --episodes 16 --out /tmp/tol
"""

from __future__ import annotations

import argparse
import csv
import datetime
import os
import sys
import time

from experiments._cli import HelpFormatter
from gem3d_jax.errors import ConfigError, cli


def perturb_keyframes(kfs, yaw_rad, offset_xy):
    """Move a batch of keyframe sequences by one pose error per episode.

    kfs: KeyframeAction with pos (B, K, 3), quat (B, K, 4) wxyz; yaw_rad (B,) signed yaw error (rad), applied about
    the world z axis to every keyframe; offset_xy (B, 2) metres, added to every keyframe's position (z unchanged).
    Returns a KeyframeAction of the same shapes (positions are not re-clipped: an error may leave the workspace)."""
    import jax
    import jax.numpy as jnp

    from envs.world import KeyframeAction
    from gem3d_jax.geometry.quaternion import quat_canonical, quat_multiply, yaw_quat

    qz = jax.vmap(yaw_quat)(jnp.asarray(yaw_rad, jnp.float32))  # (B, 4)
    quat = quat_canonical(quat_multiply(qz[:, None, :], kfs.quat))
    off = jnp.concatenate([jnp.asarray(offset_xy, jnp.float32), jnp.zeros((kfs.pos.shape[0], 1))], -1)
    return KeyframeAction(pos=kfs.pos + off[:, None, :], quat=quat, gripper_open=kfs.gripper_open,
                          ignore_collisions=kfs.ignore_collisions)


def run_task(name: str, errors: list[tuple[float, float]], episodes: int, batch: int, seed: int,
             log=print) -> list[dict]:
    """Success of ``name``'s expert under each (yaw_deg, trans_cm) error; one row per error."""
    import jax
    import numpy as np

    from envs import rollout, tasks
    from experiments.expert_success import episode_keys
    from gem3d_jax.evaluation import wilson_interval

    env = tasks.load(name)
    reset = rollout.compiled(env, "reset")
    succ_fn = rollout.compiled(env, "success")
    kf_fn = jax.jit(jax.vmap(env.expert_keyframes))
    ex = rollout.compiled(env, "execute")
    n_b = -(-episodes // batch)
    rng = np.random.default_rng(seed)
    sign = rng.choice([-1.0, 1.0], n_b * batch)  # one draw per episode, shared by every error level
    theta = rng.uniform(0, 2 * np.pi, n_b * batch)
    ok = np.zeros((len(errors), n_b * batch), bool)
    t0 = time.perf_counter()
    for bi in range(n_b):
        ids = np.arange(bi * batch, (bi + 1) * batch)
        s0 = reset(*episode_keys(env, seed, ids))
        kfs = kf_fn(s0)
        for ei, (yd, tc) in enumerate(errors):
            yaw = np.deg2rad(yd) * sign[ids]
            off = 0.01 * tc * np.stack([np.cos(theta[ids]), np.sin(theta[ids])], -1)
            kp = perturb_keyframes(kfs, yaw, off)
            s = s0
            for k in range(kp.pos.shape[1]):
                s, _ = ex(s, jax.tree.map(lambda x: x[:, k], kp))
            ok[ei, ids] = np.asarray(succ_fn(s))
        log(f"{name}: batch {bi + 1}/{n_b} ({time.perf_counter() - t0:.0f} s)")
    rows = []
    for ei, (yd, tc) in enumerate(errors):
        k = int(ok[ei, :episodes].sum())
        lo, hi = wilson_interval(k, episodes)
        rows.append(dict(task=name, yaw_deg=yd, trans_cm=tc, successes=k, episodes=episodes,
                         rate=k / episodes, ci_low=lo, ci_high=hi))
        log(f"{name}: yaw error {yd:g} deg, translation error {tc:g} cm: {k}/{episodes} ({100 * k / episodes:.0f}%, "
            f"[{100 * lo:.0f}, {100 * hi:.0f}])")
    return rows


def _floats(s: str, flag: str) -> list[float]:
    try:
        v = [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(flag, s, "must be comma-separated numbers, e.g. 0,10,20") from None
    if not v or any(x < 0 for x in v):
        raise ConfigError(flag, s, "must be one or more non-negative numbers")
    return v


@cli
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    ap.add_argument("--tasks", default="turn_tap,meat_on_grill,phone_on_base", help="comma-separated task names")
    ap.add_argument("--yaw-deg", default="0,5,10,15,20,30,45", help="yaw errors (degrees), each with no translation "
                    "error")
    ap.add_argument("--trans-cm", default="1,2,3", help="translation errors (cm), each with no yaw error")
    ap.add_argument("--episodes", type=int, default=48, help="episodes per task (the same layouts at every error)")
    ap.add_argument("--batch", type=int, default=16, help="scenes simulated at once")
    ap.add_argument("--seed", type=int, default=0, help="env seed of the layouts")
    ap.add_argument("--out", default="results/tolerance", help="writes <out>.md and <out>.csv")
    a = ap.parse_args(argv)
    from envs import tasks  # jax-free: the task names only

    names = [t for t in a.tasks.split(",") if t]
    for n in names:
        if n not in tasks.ALL_TASKS:
            raise ConfigError("--tasks", n, "must be one of " + ", ".join(tasks.ALL_TASKS))
    for flag, v in (("--episodes", a.episodes), ("--batch", a.batch)):
        if v < 1:
            raise ConfigError(flag, v, "must be an int >= 1")
    errors = [(y, 0.0) for y in _floats(a.yaw_deg, "--yaw-deg")]
    errors += [(0.0, t) for t in _floats(a.trans_cm, "--trans-cm") if t > 0]
    from envs import rollout

    rollout.enable_compilation_cache()
    t0 = time.perf_counter()
    rows = [r for n in names for r in run_task(n, errors, a.episodes, a.batch, a.seed)]
    wall = time.perf_counter() - t0
    import jax

    from gem3d_jax.checkpoint import write_text_atomic

    d = jax.devices()[0]
    cmd = "python -m experiments.tolerance " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [
        "# Expert success under a pose error of every keyframe",
        "",
        "The scripted expert's keyframes, every one moved by the same error per episode (yaw about the world z axis "
        "with a random sign, or a translation in the table plane in a random direction), executed by the same "
        "controller and physics (`experiments/tolerance.py`). The same layouts at every error; success with its "
        "95% Wilson interval.",
        "",
        f"Command: `{cmd}`; device {d.platform} ({getattr(d, 'device_kind', '')}), {os.cpu_count()} CPU cores; "
        f"{wall:.0f} s; {datetime.date.today().isoformat()}.",
        "",
        "| task | yaw error (deg) | translation error (cm) | success | 95% interval |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['task']} | {r['yaw_deg']:g} | {r['trans_cm']:g} | {r['successes']} / {r['episodes']} "
                     f"({100 * r['rate']:.0f}%) | [{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}] |")
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    write_text_atomic(a.out + ".md", "\n".join(lines) + "\n")
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(a.out + ".csv", buf.getvalue())
    print(f"wrote {a.out}.md and .csv after {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
