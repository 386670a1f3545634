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

from .. import buffers
from ..parallel import SIMD_OPTIONS, ensure_loaded, launch_rows
from ..raster import GBuffer, pixel_albedo
from ..sampling import tangent_frame
from ..settings import Settings
from ..sh import sh_basis
from .common import (PAT_C, PAT_R, PAT_X, PAT_Y, PAT_Z, Frame, LightMatrix, OcclusionParams, OcclusionResult,
                     derive_params, light_matrix, near_limit, pattern_arrays, pattern_set, sample_occluded)

wp.set_module_options(SIMD_OPTIONS)


def _make_sampler(bands: int):
    """The SSDO sampling kernel for one band count (the SH sums unroll at compile time, which keeps
    the sample loop free of inner loops and in SIMD lanes on CPU)."""
    nb = bands * bands

    def sample_direct_light(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3),
                            planes: wp.array2d(dtype=float), gb_normal: wp.array2d(dtype=wp.vec3),
                            gb_prim: wp.array2d(dtype=wp.int32), face_albedo: wp.array(dtype=wp.vec3),
                            pattern: wp.array2d(dtype=float),
                            light: wp.array(dtype=LightMatrix), out_ao: wp.array2d(dtype=float),
                            out_radiance: wp.array2d(dtype=wp.vec3)):
        r, col = wp.tid()
        row = row0 + r
        x = gb_position[row, col]
        if x[2] >= 0.0:
            out_ao[row, col] = 0.0
            out_radiance[row, col] = wp.vec3(0.0)
            return
        frame = tangent_frame(gb_normal[row, col])
        near = near_limit(p, x)
        lm = light[0]
        occ = float(0.0)
        acc_r = float(0.0)
        acc_g = float(0.0)
        acc_b = float(0.0)
        i = pattern_set(p, row, col) * p.stride
        end = i + p.stride
        while i < end:  # branch-free body over plain float loads: runs in SIMD lanes on CPU
            w = frame * wp.vec3(pattern[PAT_X, i], pattern[PAT_Y, i], pattern[PAT_Z, i])
            c = pattern[PAT_C, i]
            h = sample_occluded(p, planes, x + w * (pattern[PAT_R, i] * p.radius), near)
            occ += c * h
            y = sh_basis(w, wp.static(bands))
            co = c * (1.0 - h)  # open samples gather the light from their direction
            for k in range(wp.static(nb)):
                acc_r += co * y[k] * lm[k, 0]
                acc_g += co * y[k] * lm[k, 1]
                acc_b += co * y[k] * lm[k, 2]
            i += 1
        out_ao[row, col] = wp.clamp(1.0 - occ, 0.0, 1.0)
        albedo = pixel_albedo(gb_prim[row, col], face_albedo)
        out_radiance[row, col] = wp.cw_mul(albedo, wp.max(wp.vec3(acc_r, acc_g, acc_b), wp.vec3(0.0)))

    return wp.Kernel(sample_direct_light, key=f"sample_direct_light_{bands}", module=wp.get_module(__name__))


SAMPLERS = {bands: _make_sampler(bands) for bands in range(1, 5)}


def ssdo(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    pattern = pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    res = OcclusionResult(ao=buffers.empty(gbuffer.shape, float, device), bands=settings.bands,
                          radiance=buffers.empty(gbuffer.shape, wp.vec3, device))
    t0 = time.perf_counter()
    launch_rows(SAMPLERS[settings.bands], gbuffer.shape,
                [params, gbuffer.position, gbuffer.plane, gbuffer.sh_normal, gbuffer.prim_index, gbuffer.face_albedo,
                 pattern, light_matrix(frame.light_sh, device), res.ao, res.radiance], device)
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
