"""Pictures of every task: the front view and the 8 surrounding views of one reset, in one PNG per task.

    python -m experiments.pictures --out docs/tasks --size 128

Rendered by the envs ray caster (no physics is compiled: resets are kinematics only).
"""

from __future__ import annotations

import argparse
import os
import sys

from experiments._cli import HelpFormatter, TASK_NAMES
from gem3d_jax.errors import cli


@cli
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--out", default="docs/tasks", help="folder of the PNGs")
    p.add_argument("--size", type=int, default=128, help="image side, pixels")
    p.add_argument("--seed", type=int, default=0, help="layout seed")
    p.add_argument("--tasks", default="all", help=f"comma list of {TASK_NAMES}, or all")
    args = p.parse_args(argv)
    from envs import tasks as task_lib
    from gem3d_jax.config import check_image_size

    check_image_size(args.size, args.size, ("--size", "--size"))
    names = list(task_lib.ALL_TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in names:
        task_lib.task_class(t)  # UnknownNameError listing the tasks, before anything is rendered or written
    os.environ.setdefault("MPLBACKEND", "Agg")
    import jax
    import matplotlib.pyplot as plt
    import numpy as np

    import envs
    from envs import cameras

    tasks = names
    os.makedirs(args.out, exist_ok=True)
    rig = cameras.named_rig("surround8", args.size, args.size)
    for t in tasks:
        env = envs.load(t)
        var = args.seed % env.num_variations
        s = jax.jit(env.reset)(jax.random.key(args.seed), var)
        obs = env.render(s, rig, args.size, args.size)
        rgb = np.asarray(obs.rgb)
        fig = plt.figure(figsize=(10, 4.2))
        ax = fig.add_axes([0.0, 0.0, 0.4, 0.92])
        ax.imshow(rgb[8])
        ax.set_title(f"{t}: \"{env.instruction(var)}\" (front)", fontsize=8)
        ax.axis("off")
        for v in range(8):
            a = fig.add_axes([0.41 + 0.147 * (v % 4), 0.47 - 0.47 * (v // 4), 0.14, 0.45])
            a.imshow(rgb[v])
            a.set_title(f"surround {v} ({45 * v} deg)", fontsize=6)
            a.axis("off")
        path = os.path.join(args.out, f"{t}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        print(f"{path}: {os.path.getsize(path) // 1024} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
