"""Collect expert demonstrations.

    python -m experiments.collect --task close_jar --episodes 20 --views front          # policy data
    python -m experiments.collect --task close_jar --episodes 50 --views surround8      # pretraining data
    python -m experiments.collect --task all-pretrain --episodes 50 --views surround8   # the 4 pretraining tasks

Episodes go to ``--out/<task>/episode_<seed>_<index>.npz`` (format: envs/episodes.py). Existing episodes are
kept, so an interrupted collection resumes. Prints one summary line per task: expert success, compile time and
episodes/s (run time only).
"""

from __future__ import annotations

import argparse
import sys

from experiments._cli import HelpFormatter, TASK_NAMES
from gem3d_jax.errors import cli


@cli
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--task", required=True, help=f"a task name ({TASK_NAMES}), a comma list, 'all' or 'all-pretrain'")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task (attempted)")
    p.add_argument("--views", default="front", choices=["front", "surround8"],
                   help="front: the policy camera; surround8: the 8 pretraining cameras + front")
    p.add_argument("--out", default="data/demos", help="episodes root (<out>/<task>/episode_*.npz)")
    p.add_argument("--height", type=int, default=64, help="image height, pixels")
    p.add_argument("--width", type=int, default=64, help="image width, pixels")
    p.add_argument("--batch-size", type=int, default=16, help="scenes simulated in one batched call")
    p.add_argument("--seed", type=int, default=0, help="collection seed (episode i: fold_in(key(seed), i))")
    p.add_argument("--no-seg", action="store_true", help="do not store segmentation")
    args = p.parse_args(argv)
    from gem3d_jax.config import CollectConfig
    from gem3d_jax.errors import ConfigError, as_flag

    try:  # the domains of a run's collection settings, before anything is compiled or written
        CollectConfig(episodes=args.episodes, height=args.height, width=args.width, batch_size=args.batch_size,
                      seed=args.seed)
    except ConfigError as e:
        raise as_flag(e.prefixed("", "CollectConfig")) from None
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    import envs
    from envs.collect import collect

    if args.task == "all":
        tasks = list(envs.ALL_TASKS)
    elif args.task == "all-pretrain":
        tasks = list(envs.PRETRAIN_TASKS)
    else:
        tasks = [t.strip() for t in args.task.split(",") if t.strip()]
    for t in tasks:
        envs.load(t)  # unknown names fail here, before any work
    for t in tasks:
        stats = collect(
            t, args.episodes, args.out, views=args.views, height=args.height, width=args.width,
            batch_size=args.batch_size, seed=args.seed, store_seg=not args.no_seg,
        )
        print(stats.summary(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
