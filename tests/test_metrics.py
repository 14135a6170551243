"""gem3d_jax.metrics (PSNR, SSIM) against scikit-image."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy import ndimage
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from gem3d_jax import metrics

_psnr = jax.jit(metrics.psnr)
_ssim = jax.jit(metrics.ssim, static_argnames=("max_val", "filter_size", "sigma", "k1", "k2", "return_map"))


def _sk_ssim(a, b, data_range=1.0):
    return structural_similarity(a.astype(np.float64), b.astype(np.float64), gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=data_range, channel_axis=-1)


def _pairs():
    rng = np.random.default_rng(0)
    out = []
    # smooth image + noise of several levels, a very bright / dark one, and unrelated noise
    base = ndimage.gaussian_filter(rng.random((40, 36, 3)), sigma=(3, 3, 0))
    base = (base - base.min()) / (base.max() - base.min())
    for s in (0.01, 0.05, 0.2):
        out.append((base, np.clip(base + s * rng.normal(size=base.shape), 0, 1)))
    out.append((0.9 + 0.1 * base, 0.9 + 0.1 * np.roll(base, 2, axis=1)))
    out.append((0.02 * base, 0.02 * base[::-1]))
    out.append((rng.random((40, 36, 3)), rng.random((40, 36, 3))))
    return [(a.astype(np.float32), b.astype(np.float32)) for a, b in out]


def test_ssim_matches_skimage_batched():
    pairs = _pairs()
    a = np.stack([p[0] for p in pairs])
    b = np.stack([p[1] for p in pairs])
    got = np.asarray(_ssim(a, b))
    assert got.shape == (len(pairs),)
    ref = np.array([_sk_ssim(x, y) for x, y in pairs])
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert abs(float(_ssim(a[0], a[0])) - 1.0) < 1e-6
    smap = _ssim(a[0], b[0], return_map=True)
    assert smap.shape == (30, 26, 3)


def test_ssim_data_range_and_single_channel():
    a, b = _pairs()[1]
    np.testing.assert_allclose(float(_ssim(255 * a, 255 * b, max_val=255.0)), _sk_ssim(255 * a, 255 * b, 255.0),
                               atol=1e-4)
    np.testing.assert_allclose(float(_ssim(a[..., :1], b[..., :1])), _sk_ssim(a[..., :1], b[..., :1]), atol=1e-4)


def test_psnr_matches_skimage():
    pairs = _pairs()
    a = np.stack([p[0] for p in pairs])
    b = np.stack([p[1] for p in pairs])
    got = np.asarray(_psnr(a, b))
    ref = [peak_signal_noise_ratio(x.astype(np.float64), y.astype(np.float64), data_range=1.0) for x, y in pairs]
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    np.testing.assert_allclose(float(metrics.psnr(255 * a[0], 255 * b[0], max_val=255.0)), ref[0], rtol=1e-5)
    assert np.isinf(float(_psnr(a[0], a[0])))
    np.testing.assert_allclose(np.asarray(metrics.mse(a, b)), np.mean((a - b) ** 2, axis=(1, 2, 3)), rtol=1e-5)


def test_metrics_bad_input():
    x = np.zeros((8, 8, 3), np.float32)
    with pytest.raises(ValueError, match="smaller than the SSIM filter"):
        metrics.ssim(x, x)
    with pytest.raises(ValueError, match="equal shapes"):
        metrics.psnr(x, x[:4])
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W, C\)"):
        metrics.psnr(x[0], x[0])


def test_masked_psnr_and_mean_psnr():
    """Masked PSNR is the PSNR of the valid pixels only; ``mean_psnr`` averages the images that have one."""
    pairs = _pairs()[:3]
    a = np.stack([p[0] for p in pairs])
    b = np.stack([p[1] for p in pairs])
    mask = np.zeros(a.shape[:3], bool)
    mask[0, :20] = True  # image 0: top half only
    mask[1] = True  # image 1: everything; image 2: nothing
    got = np.asarray(metrics.psnr(a, b, mask=mask, min_mse=1e-10))
    ref0 = peak_signal_noise_ratio(a[0, :20].astype(np.float64), b[0, :20].astype(np.float64), data_range=1.0)
    ref1 = peak_signal_noise_ratio(a[1].astype(np.float64), b[1].astype(np.float64), data_range=1.0)
    np.testing.assert_allclose(got[:2], [ref0, ref1], rtol=1e-5)
    assert got[2] == pytest.approx(100.0)  # no valid pixel: MSE 0, floored at 1e-10
    np.testing.assert_allclose(float(metrics.mean_psnr(a, b, mask)), (ref0 + ref1) / 2, rtol=1e-5)
    per_image = np.asarray([True, False, True])  # an image mask keeps whole images
    full = [peak_signal_noise_ratio(a[i].astype(np.float64), b[i].astype(np.float64), data_range=1.0) for i in (0, 2)]
    np.testing.assert_allclose(float(metrics.mean_psnr(a, b, per_image)), np.mean(full), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.mse(a, b, mask))[2], 0.0)
