"""SSSHO (the paper, step 2): per-pixel SH vectors of the occlusion function from screen-space samples.

Each pixel shoots the N samples of its pattern set (directions in the tangent frame of the shading
normal, distances up to R, uniform in the hemisphere's volume), tests each against the G-buffer with
the shared ``sample_occluded``, and accumulates the occluded directions' SH (estimators in
``common``). The SH of a direction is a polynomial: the loop sums its bare monomials
(``sh_monomials``, no transcendental function, the constants applied once per pixel) times the 0/1
test result, into accumulators of exactly bands^2 floats (one compiled kernel per band count). The
loop body has no branch, so on CPU it runs 8 samples per SIMD instruction (``parallel.SIMD_OPTIONS``).
"""
from __future__ import annotations

import time

import numpy as np
import warp as wp

from .. import buffers
from ..parallel import SIMD_OPTIONS, ensure_loaded, launch_rows
from ..raster import GBuffer
from ..sampling import tangent_frame
from ..settings import Settings
from ..sh import sh_from_monomials, sh_monomials, sh_zonal_rotate, vec16
from .common import (K0_INV, PAT_C, PAT_R, PAT_X, PAT_Y, PAT_Z, Frame, LightMatrix, OcclusionParams, OcclusionResult,
                     derive_params, light_matrix, near_limit, pattern_arrays, pattern_set, sample_occluded)

wp.set_module_options(SIMD_OPTIONS)


def _make_sampler(bands: int, want_shv: bool):
    """The sampling kernel for one band count, with or without shV. The accumulators are vectors of
    exactly bands^2 floats and the SH polynomial's band branches fold at compile time: the SH sums
    are the loop's only per-sample cost beyond SSAO's."""
    nb = bands * bands
    vecn = wp.types.vector(length=nb, dtype=wp.float32)

    def sample_sh_occlusion(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3),
                            planes: wp.array2d(dtype=float), gb_normal: wp.array2d(dtype=wp.vec3),
                            pattern: wp.array2d(dtype=float), fused: int,
                            light: wp.array(dtype=LightMatrix), out_ao: wp.array2d(dtype=float),
                            out_shv: wp.array2d(dtype=vec16), out_sht: wp.array2d(dtype=vec16),
                            out_lit: wp.array2d(dtype=wp.vec4)):
        r, col = wp.tid()
        row = row0 + r
        x = gb_position[row, col]
        if x[2] >= 0.0:
            out_ao[row, col] = 0.0
            if wp.static(want_shv):
                out_shv[row, col] = vec16()
            if fused != 0:
                out_lit[row, col] = wp.vec4(0.0)
            else:
                out_sht[row, col] = vec16()
            return
        n = gb_normal[row, col]
        frame = tangent_frame(n)
        near = near_limit(p, x)
        occ_v = vecn()
        occ_t = vecn()
        i = pattern_set(p, row, col) * p.stride
        end = i + p.stride
        while i < end:  # branch-free body over plain float loads: runs in SIMD lanes on CPU
            w = frame * wp.vec3(pattern[PAT_X, i], pattern[PAT_Y, i], pattern[PAT_Z, i])
            h = sample_occluded(p, planes, x + w * (pattern[PAT_R, i] * p.radius), near)
            y = sh_monomials(w, wp.static(bands))  # constants applied once, after the loop
            hc = h * pattern[PAT_C, i]
            for k in range(wp.static(nb)):
                occ_t[k] += y[k] * hc
                if wp.static(want_shv):
                    occ_v[k] += y[k] * h
            i += 1
        open_t = sh_zonal_rotate(p.open_t, n, wp.static(bands))
        sum_t = vec16()
        for k in range(wp.static(nb)):
            sum_t[k] = occ_t[k]
        sum_t = sh_from_monomials(sum_t, wp.static(bands))
        sht = vec16()
        for k in range(wp.static(nb)):
            sht[k] = open_t[k] - sum_t[k]
        if wp.static(want_shv):
            open_v = sh_zonal_rotate(p.open_v, n, wp.static(bands))
            sum_v = vec16()
            for k in range(wp.static(nb)):
                sum_v[k] = occ_v[k]
            sum_v = sh_from_monomials(sum_v, wp.static(bands))
            shv = vec16()
            for k in range(wp.static(nb)):
                shv[k] = open_v[k] - sum_v[k] * p.two_pi_over_n
            out_shv[row, col] = shv
        ao = sht[0] * K0_INV
        out_ao[row, col] = wp.clamp(ao, 0.0, 1.0)
        if fused != 0:
            # paper step 4 taken early: shT . L (L already low-passed) while shT is in registers; blur
            # and low-pass are linear, so filtering (e, ao) afterwards equals shading the filtered shT
            lm = light[0]
            e = wp.vec3(0.0)
            for k in range(wp.static(nb)):
                e += sht[k] * wp.vec3(lm[k, 0], lm[k, 1], lm[k, 2])
            out_lit[row, col] = wp.vec4(e[0], e[1], e[2], ao)
        else:
            out_sht[row, col] = sht

    return wp.Kernel(sample_sh_occlusion, key=f"sample_sh_occlusion_{bands}_{int(want_shv)}",
                     module=wp.get_module(__name__))


SAMPLERS = {(bands, want_shv): _make_sampler(bands, want_shv) for bands in range(1, 5) for want_shv in (False, True)}


def sshao(gbuffer: GBuffer, frame: Frame, settings: Settings, pattern=None) -> OcclusionResult:
    """`pattern`: optional ``common.upload_pattern`` table replacing the seeded 4x4 pattern (tests
    use it to run one set, or one large set, at every pixel). With ``frame.fused_light`` set the
    result carries ``lit`` (unclamped irradiance and ao, before filtering) instead of shT."""
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    if pattern is None:
        pattern = pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    shape = gbuffer.shape
    fused = frame.fused_light is not None
    one = (1, 1)  # placeholder for an output this mode does not write
    res = OcclusionResult(ao=buffers.empty(shape, float, device), bands=settings.bands,
                          shV=buffers.empty(shape if frame.want_shv else one, vec16, device),
                          shT=buffers.empty(one if fused else shape, vec16, device),
                          lit=buffers.empty(shape if fused else one, wp.vec4, device))
    t0 = time.perf_counter()
    launch_rows(SAMPLERS[settings.bands, frame.want_shv], shape,
                [params, gbuffer.position, gbuffer.plane, gbuffer.sh_normal, pattern,
                 int(fused), light_matrix(frame.fused_light if fused else np.zeros((0, 3)), device),
                 res.ao, res.shV, res.shT, res.lit], device)
    if not frame.want_shv:
        res.shV = None
    if fused:
        res.shT = None
    else:
        res.lit = None
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
