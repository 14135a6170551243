"""Checks our NNX DINOv2 ViT-S/14 against timm's ``vit_small_patch14_dinov2`` at full size (depth 12, dim 384).

A seeded random state dict (every parameter redrawn, LayerScale included, as in the CI fixture) is loaded into
timm (torch, CPU, float32: the reference) and converted into ours (JAX on the default device at 'highest' matmul
precision, so no TF32). Outputs of ``forward_features`` (class + patch tokens after the final norm) are compared at
the native 518 px (37 x 37 grid) and at 224 px (position embeddings resampled, timm ``dynamic_img_size``).
Prints the max |difference| per size and exits 1 if any exceeds 1e-4.

Run where one Python has both torch and JAX (timm is pure Python; a wheel of it is enough):

    python benchmarks/check_dinov2_timm.py

Or in two steps where torch and JAX live in different environments (TORCH_PYTHON: a Python with torch + timm;
the project's Python with JAX; REF: any file path):

    $TORCH_PYTHON benchmarks/check_dinov2_timm.py --save-reference $REF   # torch + timm only
    python benchmarks/check_dinov2_timm.py --check $REF                  # JAX only
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED = 7
TOL = 1e-4
SIZES = (518, 224)


def _fixture_module():
    path = os.path.join(ROOT, "tests", "fixtures", "make_dinov2_fixture.py")
    spec = importlib.util.spec_from_file_location("make_dinov2_fixture", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make_reference() -> dict[str, np.ndarray]:
    """torch/timm side: seeded random full-size model, inputs and reference outputs."""
    fx = _fixture_module()
    fx._stub_torchvision()
    import timm
    import torch

    torch.manual_seed(0)
    model = timm.create_model("vit_small_patch14_dinov2", pretrained=False, num_classes=0, dynamic_img_size=True)
    model.eval()
    rng = np.random.default_rng(SEED)
    fx.randomize(model, rng)
    out = {f"sd/{k}": v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    with torch.no_grad():
        for s in SIZES:
            x = rng.standard_normal((1, s, s, 3)).astype(np.float32)
            t = time.time()
            y = model.forward_features(torch.from_numpy(x).permute(0, 3, 1, 2)).numpy()
            print(f"timm {s}px: {y.shape} in {time.time() - t:.2f} s "
                  f"(torch {torch.__version__}, timm {timm.__version__})")
            out[f"x_{s}"], out[f"y_{s}"] = x, y.astype(np.float32)
    return out


def check(ref: dict[str, np.ndarray]) -> int:
    """JAX side: convert, run, compare. Returns the process exit code."""
    sys.path.insert(0, ROOT)
    import jax
    import jax.numpy as jnp

    from gem3d_jax.nn.dinov2 import DinoV2ViTS14, load_dinov2_state_dict
    from flax import nnx

    sd = {k[3:]: v for k, v in ref.items() if k.startswith("sd/")}
    model = load_dinov2_state_dict(sd, nnx.eval_shape(lambda: DinoV2ViTS14(rngs=nnx.Rngs(0))))
    g, st = nnx.split(model)

    @jax.jit
    def fwd(s, x):
        o = nnx.merge(g, s)(x)
        b = x.shape[0]
        return jnp.concatenate([o["cls"][:, None], o["patch_tokens"].reshape(b, -1, o["cls"].shape[-1])], 1)

    worst = 0.0
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}")
    with jax.default_matmul_precision("highest"):
        for s in SIZES:
            got = np.asarray(fwd(st, jnp.asarray(ref[f"x_{s}"])))
            diff = float(np.abs(got - ref[f"y_{s}"]).max())
            worst = max(worst, diff)
            print(f"{s}px ({s // 14}x{s // 14} patches): max |ours - timm| = {diff:.3g} "
                  f"(output max |y| = {np.abs(ref[f'y_{s}']).max():.3g})")
    ok = worst <= TOL
    print(f"{'PASS' if ok else 'FAIL'}: max abs diff {worst:.3g} (tolerance {TOL})")
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save-reference", metavar="PATH", help="torch side only: write the reference .npz and stop")
    ap.add_argument("--check", metavar="PATH", help="JAX side only: compare against a saved reference .npz")
    args = ap.parse_args()
    if args.check:
        with np.load(args.check) as f:
            return check({k: f[k] for k in f.files})
    ref = make_reference()
    if args.save_reference:
        np.savez(args.save_reference, **ref)
        print(f"wrote {args.save_reference}")
        return 0
    return check(ref)


if __name__ == "__main__":
    sys.exit(main())
