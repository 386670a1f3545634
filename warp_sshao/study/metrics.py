"""Error of a render against a ray-traced truth (used by ``validate`` and the tests).

All metrics are over covered pixels of the truth's G-buffer (same camera, same rasterizer):
- ao: RMSE and PSNR (peak 1);
- shT: relative L2 error sum ||shT - shT_gt||^2 / sum ||shT_gt||^2 (square-rooted), first L^2 coefficients;
- shaded image: RMSE and PSNR (peak = the truth's 99.9th percentile), SSIM (scikit-image, on the
  tone-mapped sRGB images) and FLIP (flip-evaluator, LDR on the same display images).
"""
from __future__ import annotations

import math

import numpy as np


def rmse(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[mask]
    return float(np.sqrt(np.mean(d * d))) if d.size else 0.0


def psnr(err_rmse: float, peak: float) -> float:
    return float("inf") if err_rmse == 0.0 else 20.0 * math.log10(peak / err_rmse)


def sh_relative_l2(sh: np.ndarray, sh_gt: np.ndarray, mask: np.ndarray, bands: int) -> float:
    nb = bands * bands
    a = np.asarray(sh, np.float64)[mask][:, :nb]
    b = np.asarray(sh_gt, np.float64)[mask][:, :nb]
    den = float(np.sum(b * b))
    return float(np.sqrt(np.sum((a - b) ** 2) / den)) if den > 0 else 0.0


def image_metrics(rgb: np.ndarray, rgb_gt: np.ndarray, mask: np.ndarray) -> dict:
    """RMSE/PSNR on linear radiance, SSIM and FLIP on the tone-mapped sRGB display images."""
    from skimage.metrics import structural_similarity

    from ..io import to_display

    e = rmse(rgb, rgb_gt, mask)
    peak = float(np.percentile(np.asarray(rgb_gt)[mask], 99.9)) if mask.any() else 1.0
    a = to_display(rgb).astype(np.float32) / 255.0
    b = to_display(rgb_gt).astype(np.float32) / 255.0
    h, w = mask.shape
    win = min(7, h, w) if min(h, w) >= 3 else None
    if win is not None and win % 2 == 0:
        win -= 1
    ssim = float(structural_similarity(b, a, channel_axis=2, data_range=1.0, win_size=win)) if win else float("nan")
    return {"rgb_rmse": e, "rgb_psnr": psnr(e, max(peak, 1e-12)), "ssim": ssim, "flip": flip(b, a)}


def flip(reference_ldr: np.ndarray, test_ldr: np.ndarray) -> float:
    """Mean FLIP error of two sRGB display images in [0, 1] (nan if flip-evaluator is missing)."""
    try:
        import flip_evaluator
    except ImportError:  # pragma: no cover
        return float("nan")
    _, mean, _ = flip_evaluator.evaluate(np.ascontiguousarray(reference_ldr, np.float32),
                                         np.ascontiguousarray(test_ldr, np.float32), "LDR", inputsRGB=True,
                                         applyMagma=False, computeMeanError=True)
    return float(mean)


def compare(ao, ao_gt, rgb, rgb_gt, mask, sht=None, sht_gt=None, bands: int = 1) -> dict:
    """All metrics of one render against its truth (numpy arrays; sht may be None, e.g. SSAO)."""
    e = rmse(ao, ao_gt, mask)
    out = {"ao_rmse": e, "ao_psnr": psnr(e, 1.0)}
    out["sht_rel_l2"] = sh_relative_l2(sht, sht_gt, mask, bands) if sht is not None else float("nan")
    out.update(image_metrics(rgb, rgb_gt, mask))
    return out
