"""SSAO baseline: the same samples, pattern, radius and occlusion test as SSSHO, accumulated into a
scalar: ao = 1 - sum_{occluded i} c_i (the SSSHO estimator's band 0)."""
from __future__ import annotations

import time

import warp as wp

from ..parallel import ensure_loaded, launch_rows
from ..raster import GBuffer
from ..sampling import tangent_frame
from ..settings import Settings
from .common import depth_planes, Frame, OcclusionParams, OcclusionResult, derive_params, pattern_arrays, pattern_set, sample_occluded

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


@wp.kernel
def sample_ao(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3), planes: wp.array2d(dtype=wp.vec3),
              gb_normal: wp.array2d(dtype=wp.vec3), pattern: wp.array2d(dtype=wp.vec4),
              weights: wp.array2d(dtype=float), out_ao: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    x = gb_position[row, col]
    if x[2] >= 0.0:
        out_ao[row, col] = 0.0
        return
    frame = tangent_frame(gb_normal[row, col])
    s = pattern_set(p, row, col)
    occ = float(0.0)
    for i in range(p.samples):
        q = pattern[s, i]
        w = frame * wp.vec3(q[0], q[1], q[2])
        if sample_occluded(p, planes, x, x + w * (q[3] * p.radius)):
            occ += weights[s, i]
    out_ao[row, col] = wp.clamp(1.0 - occ, 0.0, 1.0)


def ssao(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    pattern, weights = pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    res = OcclusionResult(ao=wp.empty(gbuffer.shape, dtype=float, device=device), bands=1)
    t0 = time.perf_counter()
    launch_rows(sample_ao, gbuffer.shape, [params, gbuffer.position, depth_planes(gbuffer, params), gbuffer.sh_normal, pattern, weights, res.ao],
                device)
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
