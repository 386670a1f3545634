"""SSDO baseline (Ritschel et al. 2009, direct term): each unoccluded sample direction adds the incident
light from that direction, cosine-weighted: L_o = albedo * sum_{open i} c_i L_in(w_i).

Same samples, pattern, radius and occlusion test as SSSHO. L_in is evaluated from the same
camera-space lighting SH that SSSHO shades with, so the two differ only in where lighting enters:
SSDO lights every sample (3 SH dot products per sample) and can only blur the resulting radiance,
while SSSHO keeps occlusion in SH, low-pass filters it, and lights once per pixel.
"""
from __future__ import annotations

import time

import warp as wp

from ..parallel import ensure_loaded, launch_rows
from ..raster import GBuffer
from ..sampling import tangent_frame
from ..settings import Settings
from ..sh import sh_basis, sh_dot, vec16
from .common import (depth_planes, Frame, OcclusionParams, OcclusionResult, derive_params, light_vectors, pattern_arrays,
                     pattern_set, sample_occluded)

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


@wp.kernel
def sample_direct_light(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3), planes: wp.array2d(dtype=wp.vec3),
                        gb_normal: wp.array2d(dtype=wp.vec3), gb_albedo: wp.array2d(dtype=wp.vec3),
                        pattern: wp.array2d(dtype=wp.vec4), weights: wp.array2d(dtype=float),
                        light: wp.array(dtype=vec16), out_ao: wp.array2d(dtype=float),
                        out_radiance: wp.array2d(dtype=wp.vec3)):
    r, col = wp.tid()
    row = row0 + r
    x = gb_position[row, col]
    if x[2] >= 0.0:
        out_ao[row, col] = 0.0
        out_radiance[row, col] = wp.vec3(0.0)
        return
    frame = tangent_frame(gb_normal[row, col])
    s = pattern_set(p, row, col)
    nb = p.bands * p.bands
    lr = light[0]
    lg = light[1]
    lb = light[2]
    occ = float(0.0)
    acc = wp.vec3(0.0)
    for i in range(p.samples):
        q = pattern[s, i]
        w = frame * wp.vec3(q[0], q[1], q[2])
        c = weights[s, i]
        if sample_occluded(p, planes, x, x + w * (q[3] * p.radius)):
            occ += c
        else:
            y = sh_basis(w, p.bands)
            acc += c * wp.vec3(sh_dot(y, lr, nb), sh_dot(y, lg, nb), sh_dot(y, lb, nb))
    out_ao[row, col] = wp.clamp(1.0 - occ, 0.0, 1.0)
    out_radiance[row, col] = wp.cw_mul(gb_albedo[row, col], wp.max(acc, wp.vec3(0.0)))


def ssdo(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    pattern, weights = pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    light = light_vectors(frame.light_sh, device)
    res = OcclusionResult(ao=wp.empty(gbuffer.shape, dtype=float, device=device), bands=settings.bands,
                          radiance=wp.empty(gbuffer.shape, dtype=wp.vec3, device=device))
    t0 = time.perf_counter()
    launch_rows(sample_direct_light, gbuffer.shape, [params, gbuffer.position, depth_planes(gbuffer, params), gbuffer.sh_normal, gbuffer.albedo,
                                                     pattern, weights, light, res.ao, res.radiance], device)
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
