"""SSAO baseline: the same samples, pattern, radius and occlusion test as SSSHO, accumulated into a
scalar: ao = 1 - sum_{occluded i} c_i (the SSSHO estimator's band 0)."""
from __future__ import annotations

import time

import warp as wp

from .. import buffers
from ..parallel import SIMD_OPTIONS, ensure_loaded, launch_rows
from ..raster import GBuffer
from ..sampling import tangent_frame
from ..settings import Settings
from .common import (PAT_C, PAT_R, PAT_X, PAT_Y, PAT_Z, Frame, OcclusionParams, OcclusionResult, derive_params,
                     near_limit, pattern_arrays, pattern_set, sample_occluded)

wp.set_module_options(SIMD_OPTIONS)


@wp.kernel
def sample_ao(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3), planes: wp.array2d(dtype=float),
              gb_normal: wp.array2d(dtype=wp.vec3), pattern: wp.array2d(dtype=float), out_ao: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    x = gb_position[row, col]
    if x[2] >= 0.0:
        out_ao[row, col] = 0.0
        return
    frame = tangent_frame(gb_normal[row, col])
    near = near_limit(p, x)
    occ = float(0.0)
    i = pattern_set(p, row, col) * p.stride
    end = i + p.stride
    while i < end:  # branch-free body over plain float loads: runs in SIMD lanes on CPU
        w = frame * wp.vec3(pattern[PAT_X, i], pattern[PAT_Y, i], pattern[PAT_Z, i])
        occ += pattern[PAT_C, i] * sample_occluded(p, planes, x + w * (pattern[PAT_R, i] * p.radius), near)
        i += 1
    out_ao[row, col] = wp.clamp(1.0 - occ, 0.0, 1.0)


def ssao(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    pattern = pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    res = OcclusionResult(ao=buffers.empty(gbuffer.shape, float, device), bands=1)
    t0 = time.perf_counter()
    launch_rows(sample_ao, gbuffer.shape, [params, gbuffer.position, gbuffer.plane, gbuffer.sh_normal,
                                           pattern, res.ao], device)
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
