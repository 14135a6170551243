"""GEM3D pretraining: single-view RGB-D -> dense volumetric feature -> points -> Gaussians, multi-view supervised.

    python -m experiments.pretrain                                  # tiny preset: CPU, a few minutes
    python -m experiments.pretrain --preset default                 # one GPU, minutes
    python -m experiments.pretrain --preset default --method manigaussian --workdir runs/mg_default
    python -m experiments.pretrain --train.steps 500 --model.recon.use_dca false   # any field

Collects its own episodes when the data folder is empty, trains with a progress bar (loss, rate, ETA), writes
orbax checkpoints + config.json + metrics.jsonl to --workdir (re-running resumes), then evaluates on held-out
episodes (Chamfer, PSNR/SSIM on 18 novel cameras) and writes eval.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.configs import PRESETS
from gem3d_jax.errors import cli


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="experiments/configs.py (default: %(default)s)")
    p.add_argument("--method", default=None, choices=["gem3d", "manigaussian"])
    p.add_argument("--workdir", default=None)
    p.add_argument("--no-eval", action="store_true")
    args, rest = p.parse_known_args(argv)
    from experiments import configs
    from gem3d_jax import config as config_lib

    run = configs.pretrain_preset(args.preset)
    if args.method:
        run = configs.replace(run, method=args.method)
        if args.workdir is None and args.method != "gem3d":
            run = configs.replace(run, workdir=run.workdir + f"_{args.method}")
    if args.workdir:
        run = configs.replace(run, workdir=args.workdir)
    run = config_lib.apply_overrides(run, rest)
    return args, run


@cli
def main(argv=None) -> int:
    args, run = parse(sys.argv[1:] if argv is None else argv)  # a bad value stops here, before anything is written
    from envs.rollout import enable_compilation_cache  # (after parsing: --help needs no jax)

    enable_compilation_cache()
    from experiments import prepare
    from gem3d_jax.pretrain import train as train_lib

    prepare.pretrain_data(run)
    summary = train_lib.train(run)
    if summary["already_finished"]:
        print(f"already trained ({summary['steps']} steps); workdir {run.workdir}", flush=True)
    else:
        f, l = summary["first"], summary["last"]
        key = "rec" if "rec" in l else "mse"
        print(f"trained {summary['done']} steps (to step {summary['steps']}) in {summary['wall_s']:.1f} s; {key}: "
              f"{f[key]:.4g} -> {l[key]:.4g}; workdir {run.workdir}", flush=True)
    if not args.no_eval and run.train.eval_frames > 0:
        from gem3d_jax.checkpoint import write_json_atomic
        from gem3d_jax.pretrain import evaluate

        res = evaluate.evaluate(run.workdir, write_images=os.path.join(run.workdir, "novel_views.png"))
        write_json_atomic(os.path.join(run.workdir, "eval.json"), res)
        print("held-out: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
