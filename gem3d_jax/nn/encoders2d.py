"""2D image encoders giving per-pixel features: rgb (B, H, W, 3) in [0, 1] -> (B, H, W, C).

- ``SmallCNN`` (default; trained from scratch with the pretraining losses, since no weights can be downloaded):
  conv3x3 at full resolution, a stride-2 conv3x3 and a conv3x3 at half resolution, bilinear up-sampling back,
  concatenation with the full-resolution features and a 1x1 projection. Receptive field 11 px at full scale.
- ``DinoV2Encoder``: the frozen DINOv2 ViT-S/14 (384-d, paper Alg. 1) on the image resized to
  ``image_size`` (a multiple of 14), patch tokens resized bilinearly back to (H, W). Weights come from a
  user-supplied file (``gem3d_jax.nn.dinov2.load_dinov2_file``); when frozen, its output is wrapped in
  ``stop_gradient`` and its parameters are excluded from training by ``trainable_filter``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from gem3d_jax.nn.dinov2 import DinoV2ViTS14, imagenet_normalize
from gem3d_jax.nn.layers import activation, group_norm

__all__ = ["SmallCNN", "DinoV2Encoder"]


class SmallCNN(nnx.Module):
    """Per-pixel CNN features. width: channels at full resolution (2 x width at half); out_dim: C.
    x: (B, H, W, 3) in [0, 1] -> (B, H, W, out_dim)."""

    def __init__(self, out_dim: int = 32, width: int = 32, *, groups: int = 4, rngs: nnx.Rngs):
        self.out_dim = out_dim
        self.c1 = nnx.Conv(3, width, (3, 3), use_bias=False, rngs=rngs)
        self.n1 = group_norm(width, groups, rngs=rngs)
        self.c2 = nnx.Conv(width, 2 * width, (3, 3), strides=(2, 2), use_bias=False, rngs=rngs)
        self.n2 = group_norm(2 * width, groups, rngs=rngs)
        self.c3 = nnx.Conv(2 * width, 2 * width, (3, 3), use_bias=False, rngs=rngs)
        self.n3 = group_norm(2 * width, groups, rngs=rngs)
        self.proj = nnx.Conv(3 * width, out_dim, (1, 1), rngs=rngs)

    def __call__(self, rgb: jax.Array) -> jax.Array:
        act = activation("gelu")
        x = rgb * 2.0 - 1.0  # PerAct's [-1, 1] input range
        f1 = act(self.n1(self.c1(x)))
        f2 = act(self.n2(self.c2(f1)))
        f2 = act(self.n3(self.c3(f2)))
        up = jax.image.resize(f2, (*f1.shape[:3], f2.shape[-1]), method="linear")
        return self.proj(jnp.concatenate([f1, up], axis=-1))


class DinoV2Encoder(nnx.Module):
    """DINOv2 per-pixel features. image_size: the square side the image is resized to before the ViT (a
    multiple of the patch size; paper: not given; ManiGaussian's DINOv2 option used 1792 px for 128 px images,
    we default to 224). freeze: stop gradients (paper: frozen). vit: a DinoV2ViTS14 (random until loaded).
    x: (B, H, W, 3) in [0, 1] -> (B, H, W, vit.dim)."""

    def __init__(self, vit: DinoV2ViTS14 | None = None, *, image_size: int = 224, freeze: bool = True,
                 rngs: nnx.Rngs):
        self.vit = vit if vit is not None else DinoV2ViTS14(rngs=rngs)
        if image_size % self.vit.patch_size:
            raise ValueError(f"dino image_size ({image_size}) must be a multiple of {self.vit.patch_size}")
        self.image_size, self.freeze = image_size, freeze
        self.out_dim = self.vit.dim

    def __call__(self, rgb: jax.Array) -> jax.Array:
        b, h, w, _ = rgb.shape
        s = self.image_size
        x = jax.image.resize(imagenet_normalize(rgb), (b, s, s, 3), method="linear", antialias=True)
        tok = self.vit(x)["patch_tokens"]  # (B, s/14, s/14, 384)
        feats = jax.image.resize(tok, (b, h, w, tok.shape[-1]), method="linear")
        return jax.lax.stop_gradient(feats) if self.freeze else feats
