"""SSAO baseline: the same samples, pattern, radius and occlusion test as SSSHO, accumulated into a
scalar: ao = 1 - sum_{occluded i} c_i (the SSSHO estimator's band 0)."""

import functools
import time

import numpy as np
import warp as wp

from ...runtime import buffers
from ...runtime.parallel import SIMD_OPTIONS, lane_module, launch_rows, pixel_lanes
from ...settings import Settings
from ..raster import GBuffer
from .common import (
    MAP_ROWS,
    MD,
    MNEAR,
    MU,
    MV,
    Frame,
    OcclusionParams,
    OcclusionResult,
    cached_table,
    derive_params,
    lane_column_of,
    lane_inputs_type,
    lane_state_type,
    lane_views,
    mapped_occluded,
    pattern_row,
    sample_rows,
)

OX, OY, OZ, C = 0, 1, 2, 3  # rows of the SSAO pattern table


def ssao_rows(pattern: np.ndarray) -> np.ndarray:
    r = sample_rows(pattern)
    return np.stack([r["ox"], r["oy"], r["oz"], r["c"]])


def _make_sampler(lanes: int):
    """The SSAO kernel for `lanes` pixel lanes (``common``: one pixel per thread on CUDA)."""
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Pattern = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)
    Inputs = lane_inputs_type(lanes)
    State = lane_state_type(lanes, MAP_ROWS)

    def sample_ao(row0: int, p: OcclusionParams, gb_position: wp.array3d(dtype=float),
                  gb_normal: wp.array3d(dtype=float), planes: wp.array2d(dtype=float),
                  pattern: wp.array2d(dtype=Pattern), out_ao: wp.array2d(dtype=float)):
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
            for k in range(MAP_ROWS):
                st[k, j] = v[k]
            covered += wp.where(v[MD] > 0.0, 1, 0)
            j += 1
        n = wp.where(covered > 0, p.samples, 0)  # a group of background pixels skips the samples
        q = pattern_row(p, row, c0)
        occ = Lanes()
        i = int(0)
        while i < n:
            pt = pattern[q, i]
            j = int(0)
            while j < wp.static(lanes):  # across pixels: SIMD lanes on CPU
                h = mapped_occluded(p, planes, wp.vec4(st[MU, j], st[MU + 1, j], st[MU + 2, j], st[MU + 3, j]),
                                    wp.vec4(st[MV, j], st[MV + 1, j], st[MV + 2, j], st[MV + 3, j]),
                                    wp.vec4(st[MD, j], st[MD + 1, j], st[MD + 2, j], st[MD + 3, j]), st[MNEAR, j],
                                    wp.vec3(pt[OX, j], pt[OY, j], pt[OZ, j]))
                occ[j] += pt[C, j] * h
                j += 1
            i += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < p.width:
                out_ao[row, col] = wp.where(st[MD, j] > 0.0, wp.clamp(1.0 - occ[j], 0.0, 1.0), 0.0)
            j += 1

    module = lane_module(__name__, lanes, SIMD_OPTIONS)
    return wp.Kernel(sample_ao, key=f"sample_ao_{lanes}", module=wp.get_module(module))


@functools.cache
def samplers(lanes: int) -> wp.Kernel:
    """The kernel for `lanes` pixel lanes, made on first use (``sshao.samplers``)."""
    return _make_sampler(lanes)


def ssao(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    device = gbuffer.device
    lanes = pixel_lanes(device)
    params = derive_params(settings, frame, lanes)
    pattern = cached_table(("ssao",), settings, lanes, device, ssao_rows)
    res = OcclusionResult(ao=buffers.empty(gbuffer.shape, float, device), bands=1)
    t0 = time.perf_counter()
    launch_rows(samplers(lanes), gbuffer.shape, [params, *lane_views(gbuffer), gbuffer.plane,
                                                 pattern, res.ao], device, lanes)
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
