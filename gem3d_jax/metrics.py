"""Image metrics on channels-last images (..., H, W, C): MSE, PSNR and SSIM (pure jnp).

SSIM follows Wang et al. 2004 as implemented by ``tf.image.ssim`` / dm-pix ``pix.ssim``: an 11-tap separable
Gaussian window (sigma 1.5) applied in 'valid' mode (the map is (H - 10) x (W - 10)), C1 = (k1 L)^2,
C2 = (k2 L)^2, population (not sample) statistics, and the per-image value is the mean of the map over
pixels and channels. It equals ``skimage.metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=L, channel_axis=-1)`` (tests/test_metrics.py checks to 1e-4).
The filter is a sum of shifted slices (no conv / matmul, hence no TF32 rounding on GPU), and the second moments
are computed on mean-centred images (shift-invariant, exact) to avoid float32 cancellation in E[x^2] - E[x]^2.

This is the project's one implementation of PSNR and SSIM: the pretraining losses log them and the evaluation
reports them through these functions. Masks (``mask``): None, (...,) per image or (..., H, W) per pixel (bool);
masked statistics are means over the valid pixels and channels. A 'same'-padded D-SSIM training loss, if one is
wanted, is a different function.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["mse", "psnr", "mean_psnr", "ssim", "gaussian_window"]


def _pair(a, b):
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"images must have equal shapes, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.ndim < 3:
        raise ValueError(f"images must have shape (..., H, W, C), got {tuple(a.shape)}")
    dtype = jnp.result_type(a.dtype, b.dtype, jnp.float32)
    return a.astype(dtype), b.astype(dtype)


def _pixel_weights(shape, mask) -> jax.Array:
    """(..., H, W, 1) float32 weights of images of shape (..., H, W, C) from a (...,) image or (..., H, W) pixel mask."""
    m = jnp.asarray(mask).astype(jnp.float32)
    while m.ndim < len(shape) - 1:
        m = m[..., None]
    return jnp.broadcast_to(m, shape[:-1])[..., None]


def _masked_sq_err(a, b, mask):
    """(summed squared error, number of valid entries) per image, both (...)."""
    m = _pixel_weights(a.shape, mask)
    se = jnp.sum((a - b) ** 2 * m, axis=(-3, -2, -1))
    cnt = jnp.sum(jnp.broadcast_to(m, a.shape), axis=(-3, -2, -1))
    return se, cnt


def mse(a: jax.Array, b: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Per-image mean squared error over (H, W, C): (..., H, W, C) x2 -> (...). With ``mask``, the mean over the
    valid pixels (and all channels); an image without a valid pixel gets 0."""
    a, b = _pair(a, b)
    if mask is None:
        return jnp.mean((a - b) ** 2, axis=(-3, -2, -1))
    se, cnt = _masked_sq_err(a, b, mask)
    return se / jnp.maximum(cnt, 1.0)


def psnr(a: jax.Array, b: jax.Array, max_val: float = 1.0, *, mask: jax.Array | None = None,
         min_mse: float = 0.0) -> jax.Array:
    """Per-image PSNR in dB, -10 log10(max(MSE, min_mse) / max_val^2): (..., H, W, C) x2 -> (...).

    +inf for identical images unless ``min_mse`` > 0 (then at most -10 log10(min_mse / max_val^2)). ``mask`` as in
    ``mse``."""
    err = mse(a, b, mask)
    if min_mse > 0:
        err = jnp.maximum(err, min_mse)
    return -10.0 * jnp.log10(err / jnp.asarray(max_val, err.dtype) ** 2)


def mean_psnr(a: jax.Array, b: jax.Array, mask: jax.Array | None = None, max_val: float = 1.0,
              min_mse: float = 1e-10) -> jax.Array:
    """() mean PSNR (dB) over the images of (..., H, W, C) x2 that have a valid pixel (``mask`` as in ``mse``);
    MSE floored at ``min_mse`` (identical images give 100 dB at the default), 0 if no image has a valid pixel."""
    a, b = _pair(a, b)
    per = psnr(a, b, max_val, mask=mask, min_mse=min_mse)
    if mask is None:
        return jnp.mean(per)
    img_ok = _masked_sq_err(a, b, mask)[1] > 0
    return jnp.sum(jnp.where(img_ok, per, 0.0)) / jnp.maximum(jnp.sum(img_ok), 1)


def gaussian_window(filter_size: int = 11, sigma: float = 1.5) -> np.ndarray:
    """(filter_size,) normalised 1-D Gaussian taps exp(-x^2 / (2 sigma^2)), x centred on the middle tap."""
    x = np.arange(filter_size, dtype=np.float64) - (filter_size - 1) / 2.0
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _filter_valid(x: jax.Array, taps: np.ndarray, axis: int) -> jax.Array:
    n = x.shape[axis] - len(taps) + 1
    out = None
    for k, w in enumerate(taps):
        term = float(w) * jax.lax.slice_in_dim(x, k, k + n, axis=axis)
        out = term if out is None else out + term
    return out


def ssim(
    a: jax.Array,
    b: jax.Array,
    max_val: float = 1.0,
    filter_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
    *,
    return_map: bool = False,
) -> jax.Array:
    """Per-image SSIM: (..., H, W, C) x2 -> (...) (or the (..., H-f+1, W-f+1, C) map with ``return_map``).

    H and W must be >= ``filter_size`` (ValueError otherwise). See the module docstring for the definition.
    """
    a, b = _pair(a, b)
    h, w = a.shape[-3], a.shape[-2]
    if isinstance(filter_size, bool) or not isinstance(filter_size, (int, np.integer)) or filter_size <= 0:
        raise ValueError(f"filter_size must be a positive int, got {filter_size!r}")
    if h < filter_size or w < filter_size:
        raise ValueError(f"images of {h}x{w} pixels are smaller than the SSIM filter ({filter_size})")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    taps = gaussian_window(int(filter_size), float(sigma))
    c1 = (k1 * max_val) ** 2
    c2 = (k2 * max_val) ** 2
    # Centre each image channel: variances/covariances are shift-invariant, the filter preserves constants.
    ac = a - jnp.mean(a, axis=(-3, -2), keepdims=True)
    bc = b - jnp.mean(b, axis=(-3, -2), keepdims=True)
    stack = jnp.stack([a, b, ac, bc, ac * ac, bc * bc, ac * bc], axis=0)
    f = _filter_valid(_filter_valid(stack, taps, axis=-3), taps, axis=-2)
    mu_a, mu_b, ma, mb, saa, sbb, sab = f
    var_a = saa - ma * ma
    var_b = sbb - mb * mb
    cov = sab - ma * mb
    num = (2.0 * mu_a * mu_b + c1) * (2.0 * cov + c2)
    den = (mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2)
    smap = num / den
    if return_map:
        return smap
    return jnp.mean(smap, axis=(-3, -2, -1))
