"""Noise removal after interleaved sampling (paper step 3).

``deinterleave``: a geometry-aware 4x4 blur. Any 4x4 window holds one pixel of each of the 16 pattern
sets, so averaging it merges their 16N directions; weights drop to zero across silhouettes and creases
(neighbours off the centre's tangent plane or with a different normal), so edges stay sharp.

``sh_lowpass``: the SH-domain Gaussian, a per-band scale g_l = exp(-l(l+1) sigma^2 / 2) (see
``sh.lowpass_factors``): a convolution of the occlusion function with a zonal Gaussian of angular
std. dev. sigma, which removes the directional noise that the blur leaves.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from .parallel import ensure_loaded, launch_rows
from .raster import GBuffer
from .sh import lowpass_factors, vec16

# Neighbours farther than this fraction of R from the centre's tangent plane are across an edge.
PLANE_TOLERANCE = 0.25
# Normal-similarity exponent: weight max(0, n_c . n)^NORMAL_POWER.
NORMAL_POWER = 8.0


@wp.kernel
def blur_deinterleave(row0: int, src: wp.array2d(dtype=Any), gb_position: wp.array2d(dtype=wp.vec3),
                      gb_normal: wp.array2d(dtype=wp.vec3), plane_tol: float, out: wp.array2d(dtype=Any)):
    r, col = wp.tid()
    row = row0 + r
    xc = gb_position[row, col]
    center = src[row, col]
    if xc[2] >= 0.0:
        out[row, col] = center
        return
    nc = gb_normal[row, col]
    h = gb_position.shape[0]
    w = gb_position.shape[1]
    acc = center * 0.0
    wsum = float(0.0)
    for dj in range(-2, 2):
        j = row + dj
        if j < 0 or j >= h:
            continue
        for di in range(-2, 2):
            i = col + di
            if i < 0 or i >= w:
                continue
            x = gb_position[j, i]
            if x[2] >= 0.0:
                continue
            plane = wp.abs(wp.dot(nc, x - xc))
            if plane > plane_tol:
                continue
            wn = wp.pow(wp.max(wp.dot(nc, gb_normal[j, i]), 0.0), NORMAL_POWER)
            wt = wn * (1.0 - plane / plane_tol)
            acc += src[j, i] * wt
            wsum += wt
    if wsum > 0.0:
        out[row, col] = acc * (1.0 / wsum)
    else:
        out[row, col] = center


# Explicit overloads so the module compiles once for every buffer type it filters.
for _t in (float, wp.vec3, vec16):
    wp.overload(blur_deinterleave, {"src": wp.array2d(dtype=_t), "out": wp.array2d(dtype=_t)})


@wp.kernel
def scale_sh(row0: int, factors: vec16, src: wp.array2d(dtype=vec16), out: wp.array2d(dtype=vec16)):
    r, col = wp.tid()
    row = row0 + r
    out[row, col] = wp.cw_mul(src[row, col], factors)


def deinterleave(src: wp.array, gbuffer: GBuffer, radius: float) -> wp.array:
    """Geometry-aware 4x4 blur of a per-pixel buffer (float, vec3 or vec16); returns a new array."""
    device = src.device
    ensure_loaded(__name__, device)
    out = wp.empty_like(src)
    tol = PLANE_TOLERANCE * (radius if math.isfinite(radius) else 1.0e30)
    launch_rows(blur_deinterleave, gbuffer.shape, [src, gbuffer.position, gbuffer.sh_normal, float(tol), out], device)
    return out


def sh_lowpass(src: wp.array, bands: int, sigma_rad: float) -> wp.array:
    """Scale each SH band by the Gaussian's zonal factor; sigma 0 returns `src` unchanged."""
    if sigma_rad <= 0.0:
        return src
    device = src.device
    ensure_loaded(__name__, device)
    f = np.zeros(16, np.float32)
    f[: bands * bands] = lowpass_factors(bands, sigma_rad)
    out = wp.empty_like(src)
    launch_rows(scale_sh, src.shape, [vec16(*f), src, out], device)
    return out
