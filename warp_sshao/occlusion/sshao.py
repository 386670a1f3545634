"""SSSHO (the paper, step 2): per-pixel SH vectors of the occlusion function from screen-space samples.

Each pixel shoots the N samples of its pattern set (directions in the tangent frame of the shading
normal, distances up to R, uniform in the hemisphere's volume), tests each against the G-buffer with
the shared ``sample_occluded``, and accumulates the occluded directions' SH (estimators in
``common``). The SH of a direction is a polynomial (``sh_basis``): no transcendental function runs in
the loop, and only occluded samples pay for it, into accumulators of exactly bands^2 floats (one
compiled kernel per band count), which keeps the cost next to SSAO's.
"""
from __future__ import annotations

import time

import numpy as np

import warp as wp

from ..parallel import ensure_loaded, launch_rows
from ..raster import GBuffer
from ..sampling import tangent_frame
from ..settings import Settings
from ..sh import sh_basis, sh_zonal_rotate, vec16
from .common import (depth_planes, Frame, OcclusionParams, OcclusionResult, derive_params, pattern_arrays, pattern_set,
                     sample_occluded, K0_INV)

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


def _make_sampler(bands: int):
    """The sampling kernel for one band count. The accumulators are vectors of exactly bands^2
    floats (the occluded samples' SH sums are the loop's only per-sample cost beyond SSAO's, so
    16-wide vectors for 9 live coefficients would cost ~15% of the kernel), and the SH polynomial's
    band branches fold at compile time."""
    nb = bands * bands
    vecn = wp.types.vector(length=nb, dtype=wp.float32)

    def sample_sh_occlusion(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3),
                            planes: wp.array2d(dtype=wp.vec3), gb_normal: wp.array2d(dtype=wp.vec3),
                            pattern: wp.array2d(dtype=wp.vec4), weights: wp.array2d(dtype=float), want_shv: int,
                            fused: int, light: wp.array(dtype=wp.vec3), out_ao: wp.array2d(dtype=float),
                            out_shv: wp.array2d(dtype=vec16), out_sht: wp.array2d(dtype=vec16),
                            out_lit: wp.array2d(dtype=wp.vec4)):
        r, col = wp.tid()
        row = row0 + r
        x = gb_position[row, col]
        if x[2] >= 0.0:
            out_ao[row, col] = 0.0
            if want_shv != 0:
                out_shv[row, col] = vec16()
            if fused != 0:
                out_lit[row, col] = wp.vec4(0.0)
            else:
                out_sht[row, col] = vec16()
            return
        n = gb_normal[row, col]
        frame = tangent_frame(n)
        s = pattern_set(p, row, col)
        occ_v = vecn()
        occ_t = vecn()
        for i in range(p.samples):
            q = pattern[s, i]
            w = frame * wp.vec3(q[0], q[1], q[2])
            if sample_occluded(p, planes, x, x + w * (q[3] * p.radius)):
                y = sh_basis(w, wp.static(bands))
                c = weights[s, i]
                for k in range(wp.static(nb)):
                    occ_t[k] += y[k] * c
                if want_shv != 0:
                    for k in range(wp.static(nb)):
                        occ_v[k] += y[k]
        open_t = sh_zonal_rotate(p.open_t, n, wp.static(bands))
        sht = vec16()
        for k in range(wp.static(nb)):
            sht[k] = open_t[k] - occ_t[k]
        if want_shv != 0:
            open_v = sh_zonal_rotate(p.open_v, n, wp.static(bands))
            shv = vec16()
            for k in range(wp.static(nb)):
                shv[k] = open_v[k] - occ_v[k] * p.two_pi_over_n
            out_shv[row, col] = shv
        ao = sht[0] * K0_INV
        out_ao[row, col] = wp.clamp(ao, 0.0, 1.0)
        if fused != 0:
            # paper step 4 taken early: shT . L (L already low-passed) while shT is in registers; blur
            # and low-pass are linear, so filtering (e, ao) afterwards equals shading the filtered shT
            e = wp.vec3(0.0)
            for k in range(wp.static(nb)):
                e += sht[k] * light[k]
            out_lit[row, col] = wp.vec4(e[0], e[1], e[2], ao)
        else:
            out_sht[row, col] = sht

    return wp.Kernel(sample_sh_occlusion, key=f"sample_sh_occlusion_{bands}", module=wp.get_module(__name__))


SAMPLERS = {bands: _make_sampler(bands) for bands in range(1, 5)}


def sshao(gbuffer: GBuffer, frame: Frame, settings: Settings, pattern=None) -> OcclusionResult:
    """`pattern`: optional (pattern, weights) device arrays replacing the seeded 4x4 pattern (tests
    use it to run one set, or one large set, at every pixel). With ``frame.fused_light`` set the
    result carries ``lit`` (unclamped irradiance and ao, before filtering) instead of shT."""
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    pattern, weights = pattern or pattern_arrays(settings.samples, settings.seed, device, settings.distances)
    shape = gbuffer.shape
    fused = frame.fused_light is not None
    one = (1, 1)  # placeholder for an output this mode does not write
    res = OcclusionResult(ao=wp.empty(shape, dtype=float, device=device), bands=settings.bands,
                          shV=wp.empty(shape if frame.want_shv else one, dtype=vec16, device=device),
                          shT=wp.empty(one if fused else shape, dtype=vec16, device=device),
                          lit=wp.empty(shape if fused else one, dtype=wp.vec4, device=device))
    light = np.zeros((16, 3), np.float32)
    if fused:
        light[: settings.bands ** 2] = frame.fused_light
    t0 = time.perf_counter()
    launch_rows(SAMPLERS[settings.bands], shape,
                [params, gbuffer.position, depth_planes(gbuffer, params), gbuffer.sh_normal, pattern, weights,
                 int(frame.want_shv), int(fused), wp.array(light, dtype=wp.vec3, device=device),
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
