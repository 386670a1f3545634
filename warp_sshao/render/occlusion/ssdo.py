"""SSDO baseline (Ritschel et al. 2009, direct term): each unoccluded sample direction adds the incident
light from that direction, cosine-weighted: L_o = albedo * sum_{open i} c_i L_in(w_i).

Same samples, pattern, radius and occlusion test as SSSHO. L_in is evaluated from the same
camera-space lighting SH that SSSHO shades with, so the two differ only in where lighting enters:
SSDO lights every sample (3 SH dot products per sample) and can only blur the resulting radiance,
while SSSHO keeps occlusion in SH, low-pass filters it, and lights once per pixel.
"""
import functools
import time

import numpy as np
import warp as wp

from ...runtime import buffers
from ...runtime.parallel import SIMD_OPTIONS, lane_module, launch_rows, pixel_lanes
from ...settings import Settings
from ...sh import sh_basis
from ..raster import GBuffer, pixel_albedo
from .common import (
    MAP_FRAME_ROWS,
    MD,
    MF,
    MNEAR,
    MU,
    MV,
    Frame,
    LightMatrix,
    OcclusionParams,
    OcclusionResult,
    cached_table,
    derive_params,
    lane_column_of,
    lane_inputs_type,
    lane_state_type,
    lane_views,
    light_matrix,
    mapped_occluded,
    pattern_row,
    sample_rows,
)

OX, OY, OZ, DX, DY, DZ, C = range(7)  # rows of the SSDO pattern table


def ssdo_rows(pattern: np.ndarray) -> np.ndarray:
    r = sample_rows(pattern)
    return np.stack([r[k] for k in ("ox", "oy", "oz", "dx", "dy", "dz", "c")])


def _make_sampler(lanes: int, bands: int, record: bool = False):
    """The SSDO sampling kernel for `lanes` pixel lanes and one band count (the SH sums unroll at
    compile time, which keeps the lane loop free of inner loops and in SIMD lanes on CPU); `record`:
    also each pixel's occluded-sample bits (``OcclusionResult.steps``, the one bounce's)."""
    nb = bands * bands
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Mask = wp.types.vector(length=lanes, dtype=wp.uint32)
    Pattern = wp.types.matrix(shape=(7, lanes), dtype=wp.float32)
    Inputs = lane_inputs_type(lanes)
    State = lane_state_type(lanes, MAP_FRAME_ROWS)

    def sample_direct_light(row0: int, p: OcclusionParams, gb_position: wp.array3d(dtype=float),
                            gb_normal: wp.array3d(dtype=float), planes: wp.array2d(dtype=float),
                            gb_prim: wp.array2d(dtype=wp.int32), face_albedo: wp.array(dtype=wp.vec3),
                            pattern: wp.array2d(dtype=Pattern),
                            light: wp.array(dtype=LightMatrix), out_ao: wp.array2d(dtype=float),
                            out_radiance: wp.array2d(dtype=wp.vec3), out_steps: wp.array3d(dtype=wp.uint32)):
        r, group = wp.tid()
        row = row0 + r
        c0 = group * wp.static(lanes)
        # the lanes' points and frames, filled here: a matrix passed to or returned from a function
        # is copied, and the copies cost more than the loop below
        st = State()
        gx = Inputs()  # loaded apart from the arithmetic, which then runs in SIMD lanes (``lane_inputs_type``)
        j = int(0)
        while j < wp.static(lanes):
            cl = wp.min(c0 + j, p.width - 1)  # past the edge: its last pixel (results never stored)
            for k in range(3):
                gx[k, j] = gb_position[row, cl, k]
                gx[3 + k, j] = gb_normal[row, cl, k]
            j += 1
        covered = int(0)
        j = int(0)
        while j < wp.static(lanes):
            v = lane_column_of(p, wp.vec3(gx[0, j], gx[1, j], gx[2, j]), wp.vec3(gx[3, j], gx[4, j], gx[5, j]))
            for k in range(MAP_FRAME_ROWS):
                st[k, j] = v[k]
            covered += wp.where(v[MD] > 0.0, 1, 0)
            j += 1
        n = wp.where(covered > 0, p.samples, 0)  # a group of background pixels skips the samples
        q = pattern_row(p, row, c0)
        lm = light[0]
        occ = Lanes()
        acc_r = Lanes()
        acc_g = Lanes()
        acc_b = Lanes()
        rec = Mask()  # occluded-sample bits of the word being filled
        if wp.static(record):
            j = int(0)
            while j < wp.static(lanes):  # all words 0 first: a background group tests no sample
                if c0 + j < p.width:
                    for wd in range(out_steps.shape[2]):
                        out_steps[row, c0 + j, wd] = wp.uint32(0)
                j += 1
        i = int(0)
        while i < n:
            pt = pattern[q, i]
            j = int(0)
            while j < wp.static(lanes):  # across pixels: SIMD lanes on CPU
                f = wp.mat33(st[MF, j], st[MF + 1, j], st[MF + 2, j], st[MF + 3, j], st[MF + 4, j],
                             st[MF + 5, j], st[MF + 6, j], st[MF + 7, j], st[MF + 8, j])
                h = mapped_occluded(p, planes, wp.vec4(st[MU, j], st[MU + 1, j], st[MU + 2, j], st[MU + 3, j]),
                                    wp.vec4(st[MV, j], st[MV + 1, j], st[MV + 2, j], st[MV + 3, j]),
                                    wp.vec4(st[MD, j], st[MD + 1, j], st[MD + 2, j], st[MD + 3, j]), st[MNEAR, j],
                                    wp.vec3(pt[OX, j], pt[OY, j], pt[OZ, j]))
                c = pt[C, j]
                occ[j] += c * h
                if wp.static(record):
                    rec[j] = rec[j] | wp.where(h > 0.0, wp.uint32(1) << wp.uint32(i % 32), wp.uint32(0))
                y = sh_basis(f * wp.vec3(pt[DX, j], pt[DY, j], pt[DZ, j]), wp.static(bands))
                co = c * (1.0 - h)  # open samples gather the light from their direction
                for k in range(wp.static(nb)):
                    acc_r[j] += co * y[k] * lm[k, 0]
                    acc_g[j] += co * y[k] * lm[k, 1]
                    acc_b[j] += co * y[k] * lm[k, 2]
                j += 1
            if wp.static(record):
                if i % 32 == 31 or i == n - 1:
                    j = int(0)
                    while j < wp.static(lanes):
                        if c0 + j < p.width:
                            out_steps[row, c0 + j, i // 32] = rec[j]
                        rec[j] = wp.uint32(0)
                        j += 1
            i += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < p.width:
                shaded = st[MD, j] > 0.0
                out_ao[row, col] = wp.where(shaded, wp.clamp(1.0 - occ[j], 0.0, 1.0), 0.0)
                albedo = pixel_albedo(gb_prim[row, col], face_albedo)
                e = wp.max(wp.vec3(acc_r[j], acc_g[j], acc_b[j]), wp.vec3(0.0))
                out_radiance[row, col] = wp.where(shaded, wp.cw_mul(albedo, e), wp.vec3(0.0))
            j += 1

    module = lane_module(f"{__name__}.rec" if record else __name__, lanes, SIMD_OPTIONS)
    key = f"sample_direct_light_{lanes}_{bands}" + ("_rec" if record else "")
    return wp.Kernel(sample_direct_light, key=key, module=wp.get_module(module))


@functools.cache
def samplers(lanes: int) -> dict:
    """The kernels for `lanes` pixel lanes, keyed by band count, made on first use, all at once
    (``sshao.samplers``)."""
    return {bands: _make_sampler(lanes, bands) for bands in range(1, 5)}


@functools.cache
def recording_samplers(lanes: int) -> dict:
    """``samplers`` that also record the occluded-sample bits, in a module of their own."""
    return {bands: _make_sampler(lanes, bands, True) for bands in range(1, 5)}


def ssdo(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    lanes = pixel_lanes(device)
    params = derive_params(settings, frame, lanes)
    pattern = cached_table(("ssdo",), settings, lanes, device, ssdo_rows)
    words = -(-settings.samples // 32)
    res = OcclusionResult(ao=buffers.empty(gbuffer.shape, float, device), bands=settings.bands,
                          radiance=buffers.empty(gbuffer.shape, wp.vec3, device),
                          steps=buffers.empty((*gbuffer.shape, words) if frame.record_steps else (1, 1, 1), wp.uint32,
                                              device))
    t0 = time.perf_counter()
    kernels = recording_samplers(lanes) if frame.record_steps else samplers(lanes)
    launch_rows(kernels[settings.bands], gbuffer.shape,
                [params, *lane_views(gbuffer), gbuffer.plane, gbuffer.prim_index, gbuffer.face_albedo,
                 pattern, light_matrix(frame.light_sh, device), res.ao, res.radiance, res.steps], device, lanes)
    if not frame.record_steps:
        res.steps = None
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
