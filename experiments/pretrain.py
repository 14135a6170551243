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
from concurrent.futures import ThreadPoolExecutor

from experiments._cli import OVERRIDES_EPILOG, HelpFormatter
from experiments.configs import PRESETS
from gem3d_jax.errors import cli


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter, epilog=OVERRIDES_EPILOG)
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="sizes, data and schedule (experiments/configs.py)")
    p.add_argument("--method", default=None, choices=["gem3d", "manigaussian"],
                   help="GEM3D or the ManiGaussian-style baseline (None: the preset's, GEM3D)")
    p.add_argument("--workdir", default=None, help="run directory (None: the preset's, runs/pretrain_<preset>)")
    p.add_argument("--show-config", action="store_true", help="print every config flag with its value and exit")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation and its picture")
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
    if args.show_config:
        from experiments._cli import config_flags

        print(config_flags(run))
        return 0
    from envs.rollout import enable_compilation_cache  # (after parsing: --help needs no jax)

    enable_compilation_cache()
    from experiments import prepare
    from gem3d_jax.pretrain import train as train_lib

    prepare.check_workdir(run)  # a run directory of other settings stops here, before any work
    # The model's initialiser (one compiled program: ~17 s on 2 cores with an empty compilation cache) is built in
    # a second thread while the collection runs; XLA compiles each program on one core.
    pool = ThreadPoolExecutor(1, thread_name_prefix="build-model")
    try:
        model = pool.submit(train_lib.build_model, run)
        prepare.pretrain_data(run)
        summary = train_lib.train(run, model=model.result())
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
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

        print("evaluating on the held-out frames ...", flush=True)
        png = os.path.join(run.workdir, "novel_views.png")
        res = evaluate.evaluate(run.workdir, write_images=png, model=summary["model"])
        write_json_atomic(os.path.join(run.workdir, "eval.json"), res)
        print(summary_lines(res, run.workdir, png), flush=True)
    return 0


def summary_lines(res: dict, workdir: str, png: str) -> str:
    """The held-out evaluation in plain words (eval.json keeps every figure)."""
    cover = res.get("object_coverage") or {}
    mean_cover = res.get("object_coverage_mean_cloud") or {}
    r_cm = 100 * res.get("cover_radius", 0.03)
    lines = [
        f"held-out frames ({res.get('frames', '?')}): reconstruction Chamfer-L2 {res['chamfer_full']:.2e} m^2 against "
        f"{res['chamfer_mean_cloud']:.2e} for the training-mean cloud (lower is better; "
        f"{res['chamfer_mean_cloud'] / max(res['chamfer_full'], 1e-12):.1f}x closer)",
    ]
    if cover:
        lines.append(f"  object points within {r_cm:.0f} cm of a predicted point: " + ", ".join(
            f"{k} {100 * v:.0f}% (mean cloud {100 * mean_cover.get(k, float('nan')):.0f}%)" for k, v in cover.items()))
    lines += [
        f"  rendered {res['novel_views']} unseen cameras: PSNR {res['psnr']:.1f} dB inside the workspace, SSIM "
        f"{res['ssim']:.2f}",
        f"  predictions depend on the input scene: {100 * res['input_dependence_pairs']:.0f}% of frame pairs",
        f"files: {os.path.join(workdir, 'eval.json')} (every metric), {png} (renders vs ground truth), "
        f"{os.path.join(workdir, 'export', 'params.npz')} (the teacher's parameters)",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
