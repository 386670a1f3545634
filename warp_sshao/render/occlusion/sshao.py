"""SSSHO (the paper, step 2): per-pixel SH vectors of the occlusion function from screen-space samples.

Each pixel shoots the N samples of its pattern set (directions in the tangent frame of the shading
normal, distances up to R, uniform in the hemisphere's volume), tests each against the G-buffer with
the shared ``common.mapped_occluded``, and accumulates the occluded directions' SH (estimators in
``common``).

The SH of a direction is a polynomial of degree < L, so the weighted SH sum over the occluded
directions is a linear function of their weighted moments of degree < L, and those moments can be
summed in the tangent frame, where every direction is a constant of the pattern: the table holds each
sample's moments times its weight (``sh.tangent_moments_np``), and they are added where the test
says occluded, one multiply-add per moment and sample. Once per pixel ``sh.rotated_monomials`` turns
the sums into camera space (the moments rotate as tensors) and ``sh_from_monomials`` into SH. The open
terms H(n) and C(n) enter the same way, as constant tangent-frame moments (``common.OPEN_*_MOMENTS``).

Occluded samples are few (figure1 1280x720, 16 samples: 5.9% of a covered pixel's samples, and 14.7%
of the samples of a 16-pixel lane group are occluded in at least one of its pixels), so the kernel
runs in two passes per chunk of 32 samples: the test pass, SSAO's loop, keeps one bit per sample and
pixel; the moment pass adds the moments of the samples occluded in some pixel of the group, and skips
the rest, whose terms are zero. The sums, and so every output, are bit-identical to one dense loop
for N <= 32. Against that loop the sampling kernel went from 1.21 to 1.12 times SSAO's (one thread,
in-process A/B, 31 interleaved repetitions); a scene where every sample is occluded somewhere pays
the dense loop's moment work plus the mask tests (~3 operations per sample).
"""
import functools
import math
import time

import numpy as np
import warp as wp

from ...runtime import buffers
from ...runtime.parallel import SIMD_OPTIONS, lane_module, launch_rows, pixel_lanes, register_block
from ...settings import Settings
from ...sh import rotated_monomials, sh_from_monomials, tangent_moments_np, vec16
from ..raster import GBuffer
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
    block_table,
    cached_table,
    derive_params,
    fused_light_matrix,
    lane_column_of,
    lane_inputs_type,
    lane_state_type,
    lane_views,
    light_matrix,
    mapped_occluded,
    pattern_row,
    pattern_table,
    sample_rows,
)
from .horizon import slice_occlusion

OX, OY, OZ, MOMENTS = 0, 1, 2, 3  # rows of ``sshao_rows``: the offsets, then from MOMENTS the moments
MASK_BITS = wp.constant(32)  # samples per chunk: one bit each in a uint32 per lane


def sshao_rows(pattern: np.ndarray, bands: int, want_shv: bool) -> np.ndarray:
    """The sample offsets, then the bands^2 tangent-frame moments of each direction times c_i (shT),
    then, with shV, times 2 pi / N (shV's uniform weight)."""
    r = sample_rows(pattern)
    sets, n = r["c"].shape
    dirs = np.stack([r["dx"], r["dy"], r["dz"]], -1).reshape(-1, 3)
    moments = tangent_moments_np(dirs, bands).T.reshape(-1, sets, n)
    rows = [r["ox"][None], r["oy"][None], r["oz"][None], moments * r["c"]]
    if want_shv:
        rows.append(moments * (2.0 * math.pi / n))
    return np.concatenate(rows)


def _make_sampler(lanes: int, bands: int, want_shv: bool, fused: bool, record: bool = False):
    """The sampling kernel for `lanes` pixel lanes, one band count, with or without shV, writing
    either (ao, shT, shV) or, fused, the shaded (irradiance, ao) (``Frame.fused_light``); `record`:
    also each pixel's occluded-sample bits (``OcclusionResult.steps``, the one bounce's). The
    accumulators are exactly bands^2 floats per pixel and the SH polynomial's band branches fold at
    compile time: the moment pass is the only per-sample cost beyond SSAO's."""
    nb = bands * bands
    Acc = wp.types.matrix(shape=(nb, lanes), dtype=wp.float32)
    block = register_block(lanes)
    Block = wp.types.matrix(shape=(nb, block), dtype=wp.float32)
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Mask = wp.types.vector(length=lanes, dtype=wp.uint32)  # bit i: sample i0 + i occluded
    Lit = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)  # (irradiance RGB, ao) per lane
    Offsets = wp.types.matrix(shape=(MOMENTS, lanes), dtype=wp.float32)
    BlockVec = wp.types.vector(length=block, dtype=wp.float32)
    nblk = lanes // block
    Inputs = lane_inputs_type(lanes)
    State = lane_state_type(lanes, MAP_FRAME_ROWS)

    def sample_sh_occlusion(row0: int, p: OcclusionParams, gb_position: wp.array3d(dtype=float),
                            gb_normal: wp.array3d(dtype=float), planes: wp.array2d(dtype=float),
                            offsets: wp.array2d(dtype=Offsets), moments: wp.array3d(dtype=BlockVec),
                            light: wp.array(dtype=LightMatrix),
                            out_ao: wp.array2d(dtype=float), out_shv: wp.array2d(dtype=vec16),
                            out_sht: wp.array2d(dtype=vec16), out_lit: wp.array2d(dtype=wp.vec4),
                            out_steps: wp.array3d(dtype=wp.uint32)):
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
        if wp.static(record):
            j = int(0)
            while j < wp.static(lanes):  # all words 0 first: a background group tests no sample
                if c0 + j < p.width:
                    for wd in range(out_steps.shape[2]):
                        out_steps[row, c0 + j, wd] = wp.uint32(0)
                j += 1
        occ_t = Acc()
        occ_v = Acc()
        i0 = int(0)
        while i0 < n:  # chunks of MASK_BITS samples
            nc = wp.min(n - i0, MASK_BITS)
            # test pass: SSAO's loop, keeping one bit per sample and lane instead of a weighted sum
            mask = Mask()
            bit = wp.uint32(1)
            i = int(0)
            while i < nc:
                pt = offsets[q, i0 + i]
                j = int(0)
                while j < wp.static(lanes):  # across pixels: SIMD lanes on CPU
                    h = mapped_occluded(p, planes, wp.vec4(st[MU, j], st[MU + 1, j], st[MU + 2, j], st[MU + 3, j]),
                                        wp.vec4(st[MV, j], st[MV + 1, j], st[MV + 2, j], st[MV + 3, j]),
                                        wp.vec4(st[MD, j], st[MD + 1, j], st[MD + 2, j], st[MD + 3, j]), st[MNEAR, j],
                                        wp.vec3(pt[OX, j], pt[OY, j], pt[OZ, j]))
                    mask[j] = mask[j] | wp.where(h > 0.0, bit, wp.uint32(0))
                    j += 1
                bit = bit << wp.uint32(1)
                i += 1
            if wp.static(record):
                j = int(0)
                while j < wp.static(lanes):
                    if c0 + j < p.width:
                        out_steps[row, c0 + j, i0 // MASK_BITS] = mask[j]
                    j += 1
            # moment pass, one register's width of lanes at a time (``parallel.register_block``: the 9
            # sums x 16 lanes of bands 3 would take 18 of AVX2's 16 registers and spill), over the
            # samples occluded in some lane of the block only, lowest bit first (the order of the dense
            # sum). Block sums of their own, added to the frame's once per chunk: the accumulators stay
            # out of the test pass's registers (with them there, clang spilled the screen map)
            b0 = int(0)
            bi = int(0)  # b0 / block
            while b0 < wp.static(lanes):
                blk_t = Block()
                blk_v = Block()
                todo = wp.uint32(0)
                j = int(0)
                while j < wp.static(block):
                    todo = todo | mask[b0 + j]
                    j += 1
                while todo != wp.uint32(0):
                    rest = todo & (todo - wp.uint32(1))
                    low = todo ^ rest
                    todo = rest
                    s = i0 + wp.bit_count(low - wp.uint32(1))
                    hm = BlockVec()
                    j = int(0)
                    while j < wp.static(block):
                        hm[j] = wp.where((mask[b0 + j] & low) != wp.uint32(0), 1.0, 0.0)
                        j += 1
                    # one vector load per moment, outside the lane loops (a load inside one kept it scalar)
                    for k in range(wp.static(nb)):
                        mt = moments[q, s, k * wp.static(nblk) + bi]
                        j = int(0)
                        while j < wp.static(block):
                            blk_t[k, j] += hm[j] * mt[j]
                            j += 1
                        if wp.static(want_shv):
                            mv = moments[q, s, (nb + k) * wp.static(nblk) + bi]
                            j = int(0)
                            while j < wp.static(block):
                                blk_v[k, j] += hm[j] * mv[j]
                                j += 1
                j = int(0)
                while j < wp.static(block):
                    for k in range(wp.static(nb)):
                        occ_t[k, b0 + j] += blk_t[k, j]
                        if wp.static(want_shv):
                            occ_v[k, b0 + j] += blk_v[k, j]
                    j += 1
                b0 += wp.static(block)
                bi += 1
            i0 += MASK_BITS
        # per pixel: open minus occluded moments, rotated to camera space; the stores follow in a
        # loop of their own so that this one stays in SIMD lanes
        if wp.static(fused):
            # paper step 4 taken early: shT . L (L already low-passed) as a dot product with the
            # monomial sums (``fused_light_matrix``); blur and low-pass are linear, so filtering
            # (e, ao) afterwards equals shading the filtered shT
            lm = light[0]
            lit = Lit()
            j = int(0)
            while j < wp.static(lanes):
                f = wp.mat33(st[MF, j], st[MF + 1, j], st[MF + 2, j], st[MF + 3, j], st[MF + 4, j],
                             st[MF + 5, j], st[MF + 6, j], st[MF + 7, j], st[MF + 8, j])
                t = vec16()
                for k in range(wp.static(nb)):
                    t[k] = p.open_t[k] - occ_t[k, j]
                m = rotated_monomials(f, t, wp.static(bands))
                e = wp.vec3(0.0)
                for k in range(wp.static(nb)):
                    e += m[k] * wp.vec3(lm[k, 0], lm[k, 1], lm[k, 2])
                lit[0, j] = e[0]
                lit[1, j] = e[1]
                lit[2, j] = e[2]
                lit[3, j] = t[0]  # ao = shT_0 / Y0 = the open weight left, 1 - sum_{occluded} c_i
                j += 1
            j = int(0)
            while j < wp.static(lanes):
                col = c0 + j
                if col < p.width:
                    out_lit[row, col] = wp.where(st[MD, j] > 0.0, wp.vec4(lit[0, j], lit[1, j], lit[2, j], lit[3, j]),
                                                 wp.vec4(0.0))
                j += 1
        else:
            ao = Lanes()
            sht = Acc()
            shv = Acc()
            j = int(0)
            while j < wp.static(lanes):
                f = wp.mat33(st[MF, j], st[MF + 1, j], st[MF + 2, j], st[MF + 3, j], st[MF + 4, j],
                             st[MF + 5, j], st[MF + 6, j], st[MF + 7, j], st[MF + 8, j])
                t = vec16()
                for k in range(wp.static(nb)):
                    t[k] = p.open_t[k] - occ_t[k, j]
                ao[j] = t[0]
                ct = sh_from_monomials(rotated_monomials(f, t, wp.static(bands)), wp.static(bands))
                for k in range(wp.static(nb)):
                    sht[k, j] = ct[k]
                if wp.static(want_shv):
                    tv = vec16()
                    for k in range(wp.static(nb)):
                        tv[k] = p.open_v[k] - occ_v[k, j]
                    cv = sh_from_monomials(rotated_monomials(f, tv, wp.static(bands)), wp.static(bands))
                    for k in range(wp.static(nb)):
                        shv[k, j] = cv[k]
                j += 1
            j = int(0)
            while j < wp.static(lanes):
                col = c0 + j
                if col < p.width:
                    shaded = st[MD, j] > 0.0
                    out_ao[row, col] = wp.where(shaded, wp.clamp(ao[j], 0.0, 1.0), 0.0)
                    c = vec16()
                    for k in range(wp.static(nb)):
                        c[k] = sht[k, j]
                    out_sht[row, col] = wp.where(shaded, c, vec16())
                    if wp.static(want_shv):
                        for k in range(wp.static(nb)):
                            c[k] = shv[k, j]
                        out_shv[row, col] = wp.where(shaded, c, vec16())
                j += 1

    module = lane_module(f"{__name__}.rec" if record else __name__, lanes, SIMD_OPTIONS)
    key = f"sample_sh_occlusion_{lanes}_{bands}_{'lit' if fused else 'shtv' if want_shv else 'sht'}"
    return wp.Kernel(sample_sh_occlusion, key=key + ("_rec" if record else ""), module=wp.get_module(module))


@functools.cache
def samplers(lanes: int) -> dict:
    """The kernels for `lanes` pixel lanes, keyed (bands, want_shv, fused): shT, shT and shV, or the
    fused (irradiance, ao) of frames that keep no SH buffers. Made on first use, every variant of a
    lane count at once (its Warp module compiles and hashes with all of them): a process builds only
    the methods and the lane count it runs (all of them at import took ~100 ms)."""
    return {(bands, want_shv, fused): _make_sampler(lanes, bands, want_shv, fused)
            for bands in range(1, 5) for want_shv, fused in ((False, False), (True, False), (False, True))}


@functools.cache
def recording_samplers(lanes: int) -> dict:
    """``samplers`` that also record the occluded-sample bits (``Frame.record_steps``), in a module of
    their own: frames without the bounce never build them."""
    return {(bands, want_shv, fused): _make_sampler(lanes, bands, want_shv, fused, True)
            for bands in range(1, 5) for want_shv, fused in ((False, False), (True, False), (False, True))}


def sample_words(settings: Settings) -> int:
    """uint32 words per pixel of the occluded-sample bits: one bit per sample."""
    return -(-settings.samples // 32)


def sshao(gbuffer: GBuffer, frame: Frame, settings: Settings, pattern: np.ndarray | None = None) -> OcclusionResult:
    """`pattern`: optional (S, N, 4) pattern (``sampling.interleaved_pattern``'s layout) replacing the
    seeded one, S = 1 without interleave (tests use it to run one set, or one large set, at every
    pixel). With ``frame.fused_light`` set the result carries ``lit`` (unclamped irradiance and ao,
    before filtering) instead of shT, and ao is None (lit's 4th channel holds it). ``settings.visibility``
    "horizon" or "bitmask" replaces the point samples by the slice walk (``horizon``)."""
    if settings.visibility != "points" and pattern is None:
        return slice_occlusion(gbuffer, frame, settings, bitmask=settings.visibility == "bitmask", ao_only=False)
    device = gbuffer.device
    lanes = pixel_lanes(device)
    fused = frame.fused_light is not None
    bands, want_shv = settings.bands, frame.want_shv and not fused
    params = derive_params(settings, frame, lanes)
    block = register_block(lanes)
    # the offsets for the test pass, the moments in register-wide blocks for the moment pass
    if pattern is None:
        offsets = cached_table(("sshao_offsets",), settings, lanes, device, lambda pat: sshao_rows(pat, 1, False)[:MOMENTS])
        moments = cached_table(("sshao", bands, want_shv), settings, lanes, device,
                               lambda pat: sshao_rows(pat, bands, want_shv)[MOMENTS:], block)
    else:
        rows = sshao_rows(pattern, bands, want_shv)
        offsets = pattern_table(rows[:MOMENTS], settings.interleave, lanes, device)
        moments = block_table(rows[MOMENTS:], settings.interleave, lanes, block, device)
    shape = gbuffer.shape
    one = (1, 1)  # placeholder for an output this mode does not write
    res = OcclusionResult(ao=buffers.empty(one if fused else shape, float, device), bands=bands,
                          shV=buffers.empty(shape if want_shv else one, vec16, device),
                          shT=buffers.empty(one if fused else shape, vec16, device),
                          lit=buffers.empty(shape if fused else one, wp.vec4, device),
                          steps=buffers.empty((*shape, sample_words(settings)) if frame.record_steps else (1, 1, 1),
                                              wp.uint32, device))
    light = fused_light_matrix(frame.fused_light, bands) if fused else np.zeros((0, 3))
    t0 = time.perf_counter()
    kernels = recording_samplers(lanes) if frame.record_steps else samplers(lanes)
    launch_rows(kernels[bands, want_shv, fused], shape,
                [params, *lane_views(gbuffer), gbuffer.plane, offsets, moments, light_matrix(light, device),
                 res.ao, res.shV, res.shT, res.lit, res.steps], device, lanes)
    if fused:
        res.ao = res.shT = None
    else:
        res.lit = None
    if not want_shv:
        res.shV = None
    if not frame.record_steps:
        res.steps = None
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res
