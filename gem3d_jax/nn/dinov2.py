"""DINOv2 ViT-S/14 in Flax NNX, and a converter from the official PyTorch / timm state-dict layout.

Architecture (timm ``vit_small_patch14_dinov2``, register-free): patch embedding Conv(3 -> 384, k = s = 14);
a class token; learned absolute position embeddings for the class token plus a 37 x 37 grid (518 px);
12 pre-norm blocks x + ls1 * Attn(LN(x)), x + ls2 * MLP(LN(x)) with 6 heads (head dim 64), qkv bias, MLP ratio 4
with exact (erf) GELU, LayerScale and LayerNorm eps 1e-6; a final LayerNorm. Depth, width and heads are
arguments so that a reduced model can be checked against a reduced timm model (the test fixture).

Position embeddings for another patch grid are resampled like timm's ``dynamic_img_size`` path (bicubic with
antialiasing = ``jax.image.resize(..., 'cubic', antialias=True)``, which matches torch to ~1e-6), or like the
official DINOv2 hub model (``pos_interp='dinov2'``: bicubic a = -0.75 without antialiasing, scale factor
(g + 0.1) / M as in its ``interpolate_pos_encoding``).

Input: images (B, H, W, 3) already normalised with the ImageNet mean / std (``imagenet_normalize``); H and W
are floored to multiples of 14 by the patch convolution. Output: dict with 'cls' (B, dim), 'patch_tokens'
(B, H // 14, W // 14, dim), both after the final LayerNorm (timm ``forward_features``).
"""

from __future__ import annotations

import math
import os
import re
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = [
    "DinoV2ViTS14",
    "load_dinov2_state_dict",
    "load_dinov2_file",
    "read_state_dict",
    "imagenet_normalize",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def imagenet_normalize(rgb: jax.Array) -> jax.Array:
    """rgb (..., 3) in [0, 1] -> (rgb - mean) / std with ImageNet statistics (what DINOv2 was trained on)."""
    return (rgb - jnp.asarray(IMAGENET_MEAN, rgb.dtype)) / jnp.asarray(IMAGENET_STD, rgb.dtype)


def _cubic_weights(t: jax.Array, a: float) -> jax.Array:
    """Keys cubic convolution weights for taps at offsets -1, 0, 1, 2 from floor(src); t (n,) -> (n, 4)."""

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return jnp.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def _resize_axis_dinov2(x: jax.Array, axis: int, out: int, scale: float) -> jax.Array:
    """torch bicubic (align_corners=False, antialias=False, a=-0.75) along ``axis`` with source = (i+0.5)*scale-0.5."""
    n = x.shape[axis]
    src = (jnp.arange(out, dtype=jnp.float32) + 0.5) * scale - 0.5
    i0 = jnp.floor(src)
    w = _cubic_weights(src - i0, -0.75)  # (out, 4)
    idx = jnp.clip(i0.astype(jnp.int32)[:, None] + jnp.arange(-1, 3)[None, :], 0, n - 1)  # (out, 4)
    xm = jnp.moveaxis(x, axis, 0)  # (n, ...)
    g = xm[idx]  # (out, 4, ...)
    y = jnp.einsum("ok,ok...->o...", w.astype(x.dtype), g)
    return jnp.moveaxis(y, 0, axis)


def _resample_grid(grid: jax.Array, gh: int, gw: int, mode: str) -> jax.Array:
    """grid (M, M, C) position embeddings -> (gh, gw, C)."""
    m_h, m_w = grid.shape[0], grid.shape[1]
    if (m_h, m_w) == (gh, gw):
        return grid
    if mode == "timm":
        return jax.image.resize(grid, (gh, gw, grid.shape[-1]), method="cubic", antialias=True)
    if mode == "dinov2":
        y = _resize_axis_dinov2(grid, 0, gh, m_h / (gh + 0.1))
        return _resize_axis_dinov2(y, 1, gw, m_w / (gw + 0.1))
    raise ValueError(f"pos_interp must be 'timm' or 'dinov2', got {mode!r}")


class _Attention(nnx.Module):
    def __init__(self, dim: int, num_heads: int, *, rngs: nnx.Rngs):
        self.num_heads = num_heads
        self.qkv = nnx.Linear(dim, 3 * dim, rngs=rngs)
        self.proj = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, n, c = x.shape
        h = self.num_heads
        qkv = self.qkv(x).reshape(b, n, 3, h, c // h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # (B, N, H, dh)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) * (c // h) ** -0.5
        out = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v)
        return self.proj(out.reshape(b, n, c))


class _Block(nnx.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, ls_init: float, *, rngs: nnx.Rngs):
        hidden = int(dim * mlp_ratio)
        self.norm1 = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)
        self.attn = _Attention(dim, num_heads, rngs=rngs)
        self.ls1 = nnx.Param(jnp.full((dim,), ls_init, jnp.float32))
        self.norm2 = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)
        self.fc1 = nnx.Linear(dim, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, dim, rngs=rngs)
        self.ls2 = nnx.Param(jnp.full((dim,), ls_init, jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x + self.ls1[...] * self.attn(self.norm1(x))
        y = self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False))
        return x + self.ls2[...] * y


class DinoV2ViTS14(nnx.Module):
    """DINOv2 ViT (default ViT-S/14: dim 384, depth 12, heads 6, 518 px position grid 37 x 37).

    Args: patch_size (14), dim (384), depth (12), num_heads (6), mlp_ratio (4.0), img_size (518: sets the stored
      position grid img_size // patch_size), layerscale_init (1e-5, timm), pos_interp ('timm' | 'dinov2').
    Call: x (B, H, W, 3) ImageNet-normalised -> {'cls': (B, dim), 'patch_tokens': (B, H//p, W//p, dim)}.
    """

    def __init__(
        self,
        *,
        patch_size: int = 14,
        dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        img_size: int = 518,
        layerscale_init: float = 1e-5,
        pos_interp: str = "timm",
        rngs: nnx.Rngs,
    ):
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        if pos_interp not in ("timm", "dinov2"):
            raise ValueError(f"pos_interp must be 'timm' or 'dinov2', got {pos_interp!r}")
        self.patch_size, self.dim, self.depth, self.num_heads = patch_size, dim, depth, num_heads
        self.pos_interp = pos_interp
        grid = img_size // patch_size
        self.patch_embed = nnx.Conv(3, dim, (patch_size, patch_size), strides=(patch_size, patch_size),
                                    padding="VALID", rngs=rngs)
        self.cls_token = nnx.Param(jax.random.normal(rngs.params(), (1, 1, dim)) * 1e-6)
        self.pos_embed = nnx.Param(jax.random.normal(rngs.params(), (1, 1 + grid * grid, dim)) * 0.02)
        self.blocks = nnx.List([_Block(dim, num_heads, mlp_ratio, layerscale_init, rngs=rngs) for _ in range(depth)])
        self.norm = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)

    def pos_embed_for(self, gh: int, gw: int) -> jax.Array:
        """(1, 1 + gh * gw, dim) position embeddings for a gh x gw patch grid (resampled if needed)."""
        pe = self.pos_embed[...]
        m = int(round(math.sqrt(pe.shape[1] - 1)))
        grid = _resample_grid(pe[0, 1:].reshape(m, m, -1), gh, gw, self.pos_interp)
        return jnp.concatenate([pe[:, :1], grid.reshape(1, gh * gw, -1)], axis=1)

    def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"DINOv2 expects (B, H, W, 3) images, got shape {x.shape}")
        if x.shape[1] < self.patch_size or x.shape[2] < self.patch_size:
            raise ValueError(f"image {x.shape[1:3]} is smaller than one {self.patch_size}-pixel patch")
        b = x.shape[0]
        t = self.patch_embed(x)  # (B, gh, gw, dim)
        gh, gw = t.shape[1], t.shape[2]
        t = t.reshape(b, gh * gw, self.dim)
        cls = jnp.broadcast_to(self.cls_token[...].astype(t.dtype), (b, 1, self.dim))
        t = jnp.concatenate([cls, t], axis=1) + self.pos_embed_for(gh, gw).astype(t.dtype)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return {"cls": t[:, 0], "patch_tokens": t[:, 1:].reshape(b, gh, gw, self.dim)}


# ----------------------------------------------------------------------------------------------------------
# State-dict conversion

_IGNORED = re.compile(r"^(mask_token|head\..*|fc_norm\..*|norm_pre\..*)$")


def _canonical_keys(state_dict: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Strips 'module.' / 'backbone.' prefixes and the official repo's block chunking ('blocks.0.3.' -> 'blocks.3.')."""
    out = {}
    for k, v in state_dict.items():
        for prefix in ("module.", "backbone."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        k = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k) if re.match(r"^blocks\.\d+\.\d+\.", k) else k
        out[k] = np.asarray(v)
    return out


def _expected(model: DinoV2ViTS14) -> dict[str, tuple[tuple[int, ...], object]]:
    """state-dict key -> (torch shape, setter(np.ndarray))."""
    d, p = model.dim, model.patch_size
    exp: dict[str, tuple[tuple[int, ...], object]] = {}

    def put(var, transform=lambda a: a):
        def setter(a):
            var.value = jnp.asarray(transform(a), jnp.float32)
        return setter

    exp["cls_token"] = ((1, 1, d), put(model.cls_token))
    exp["pos_embed"] = ((1, -1, d), put(model.pos_embed))
    exp["patch_embed.proj.weight"] = ((d, 3, p, p), put(model.patch_embed.kernel, lambda a: a.transpose(2, 3, 1, 0)))
    exp["patch_embed.proj.bias"] = ((d,), put(model.patch_embed.bias))
    exp["norm.weight"] = ((d,), put(model.norm.scale))
    exp["norm.bias"] = ((d,), put(model.norm.bias))
    for i, blk in enumerate(model.blocks):
        hidden = blk.fc1.kernel.shape[1]
        pre = f"blocks.{i}."
        exp[pre + "norm1.weight"] = ((d,), put(blk.norm1.scale))
        exp[pre + "norm1.bias"] = ((d,), put(blk.norm1.bias))
        exp[pre + "attn.qkv.weight"] = ((3 * d, d), put(blk.attn.qkv.kernel, lambda a: a.T))
        exp[pre + "attn.qkv.bias"] = ((3 * d,), put(blk.attn.qkv.bias))
        exp[pre + "attn.proj.weight"] = ((d, d), put(blk.attn.proj.kernel, lambda a: a.T))
        exp[pre + "attn.proj.bias"] = ((d,), put(blk.attn.proj.bias))
        exp[pre + "ls1.gamma"] = ((d,), put(blk.ls1))
        exp[pre + "norm2.weight"] = ((d,), put(blk.norm2.scale))
        exp[pre + "norm2.bias"] = ((d,), put(blk.norm2.bias))
        exp[pre + "mlp.fc1.weight"] = ((hidden, d), put(blk.fc1.kernel, lambda a: a.T))
        exp[pre + "mlp.fc1.bias"] = ((hidden,), put(blk.fc1.bias))
        exp[pre + "mlp.fc2.weight"] = ((d, hidden), put(blk.fc2.kernel, lambda a: a.T))
        exp[pre + "mlp.fc2.bias"] = ((d,), put(blk.fc2.bias))
        exp[pre + "ls2.gamma"] = ((d,), put(blk.ls2))
    return exp


def load_dinov2_state_dict(state_dict: Mapping[str, np.ndarray], model: DinoV2ViTS14) -> DinoV2ViTS14:
    """Copies a PyTorch (official DINOv2 or timm) ViT state dict into ``model`` in place and returns it.

    ``model`` may be abstract (``nnx.eval_shape(lambda: DinoV2ViTS14(...))``): every parameter is overwritten.

    state_dict: key -> array in torch layout (Linear weights (out, in), conv (out, in, kh, kw)); numpy or
    anything ``np.asarray`` takes. Accepted extras: 'mask_token' and classifier 'head.*' (ignored). The stored
    position grid may differ from the model's (it replaces the model's; resampled per input size at call).
    Raises KeyError for missing keys, ValueError for unexpected keys (e.g. 'reg_token': register models are
    not supported), shape mismatches, or non-finite values, naming the key.
    """
    sd = _canonical_keys(state_dict)
    if "reg_token" in sd:
        raise ValueError("state dict has 'reg_token': DINOv2 models with registers are not supported")
    exp = _expected(model)
    missing = sorted(set(exp) - set(sd))
    if missing:
        raise KeyError(f"DINOv2 state dict is missing {len(missing)} keys, e.g. {missing[:5]}")
    unexpected = sorted(k for k in sd if k not in exp and not _IGNORED.match(k))
    if unexpected:
        raise ValueError(f"DINOv2 state dict has {len(unexpected)} unexpected keys, e.g. {unexpected[:5]} "
                         f"(model depth {model.depth}, dim {model.dim})")
    for key, (shape, setter) in exp.items():
        a = np.asarray(sd[key], np.float32)
        ok = a.ndim == len(shape) and all(s == -1 or s == t for s, t in zip(shape, a.shape))
        if key == "pos_embed" and ok:
            m = math.isqrt(a.shape[1] - 1)
            ok = m * m == a.shape[1] - 1
        if not ok:
            raise ValueError(f"DINOv2 state dict key {key!r} has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"DINOv2 state dict key {key!r} holds NaN or Inf")
        setter(a)
    return model


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a state dict from .npz, .safetensors (needs the safetensors package) or .pth / .pt (needs torch).

    A .pth holding {'model': ...} or {'state_dict': ...} is unwrapped. Returns key -> float32 numpy arrays."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"DINOv2 weights file not found: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        with np.load(path) as f:
            return {k: np.asarray(f[k], np.float32) for k in f.files}
    if ext == ".safetensors":
        try:
            from safetensors.numpy import load_file
        except ImportError as e:  # pragma: no cover - optional dependency
            raise ImportError("reading .safetensors needs the 'safetensors' package (pip install safetensors)") from e
        return {k: np.asarray(v, np.float32) for k, v in load_file(path).items()}
    if ext in (".pth", ".pt", ".bin"):
        try:
            import torch
        except ImportError as e:  # pragma: no cover - optional dependency
            raise ImportError(f"reading {ext} files needs PyTorch; convert to .npz with numpy instead") from e
        obj = torch.load(path, map_location="cpu", weights_only=True)
        for wrap in ("model", "state_dict", "teacher"):
            if isinstance(obj, dict) and wrap in obj and isinstance(obj[wrap], dict):
                obj = obj[wrap]
        return {k: v.detach().float().numpy() for k, v in obj.items() if hasattr(v, "detach")}
    raise ValueError(f"unknown weights file type {ext!r} for {path} (use .npz, .safetensors or .pth)")


def load_dinov2_file(
    path: str | os.PathLike, model: DinoV2ViTS14 | None = None, *, num_heads: int | None = None,
    pos_interp: str = "timm", rngs: nnx.Rngs | None = None,
) -> DinoV2ViTS14:
    """Loads DINOv2 weights from a file into ``model`` or, if None, into a new model whose depth, width,
    patch size and MLP width are read from the state dict (heads: ``num_heads`` or dim // 64, DINOv2's rule)."""
    sd = _canonical_keys(read_state_dict(path))
    if model is None:
        if "patch_embed.proj.weight" not in sd or "pos_embed" not in sd:
            raise KeyError(f"{path}: not a ViT state dict (no 'patch_embed.proj.weight' / 'pos_embed')")
        dim, _, p, _ = sd["patch_embed.proj.weight"].shape
        depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"^blocks\.(\d+)\.", k)))
        hidden = sd["blocks.0.mlp.fc1.weight"].shape[0]
        grid = math.isqrt(sd["pos_embed"].shape[1] - 1)
        del rngs  # abstract construction (no random init): every parameter is overwritten by the loader
        model = nnx.eval_shape(lambda: DinoV2ViTS14(
            patch_size=int(p), dim=int(dim), depth=depth, num_heads=num_heads or max(1, int(dim) // 64),
            mlp_ratio=hidden / dim, img_size=grid * int(p), pos_interp=pos_interp, rngs=nnx.Rngs(0),
        ))
    return load_dinov2_state_dict(sd, model)
