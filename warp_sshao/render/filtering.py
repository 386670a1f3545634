"""Noise removal after interleaved sampling (paper step 3).

``deinterleave``: a geometry-aware 4x4 blur, run as a horizontal then a vertical pass over taps
-2..+2, the end taps (the same ``col % 4`` class) at half weight. Every window holds each ``col % 4``
(``row % 4``) class at weight 1, so the two passes together merge all 16 pattern sets (16N directions)
per pixel; the window is centred, so a linear gradient of the estimate passes unbiased (the 4-tap
window -2..+1 shifts it by half a pixel per pass: sshao bitmask 1 x 8, AO PSNR against the ray-traced
truth, 320x240, mean of five scenes 30.91 -> 31.42 dB, corner 34.00 -> 35.28; ssao-16 24.06 -> 24.13).
Weights drop to zero across silhouettes and creases (a neighbour farther than a fraction of R from the
centre's tangent plane, or with a different normal), so edges stay sharp.

``sh_lowpass``: the SH-domain Gaussian, a per-band scale g_l = exp(-l(l+1) sigma^2 / 2) (see
``sh.lowpass_factors``), i.e. the occlusion function convolved with a zonal Gaussian of angular
std. dev. sigma. When the blur runs it applies the scale in its last pass (no extra pass).
"""

import functools
import math
from typing import Any

import numpy as np
import warp as wp

from ..runtime import buffers
from ..runtime.parallel import (
    FMA_OPTIONS,
    SIMD_OPTIONS,
    ensure_loaded,
    lane_module,
    launch_items,
    launch_rows,
    nonzero_items,
    pixel_lanes,
)
from ..sh import lowpass_factors, vec16
from .raster import GBuffer
from .shading import Quadric, exit_radiance, quadric_channel, quadric_irradiance

wp.set_module_options(FMA_OPTIONS)

# Neighbours farther than this fraction of R from the centre's tangent plane are across an edge.
PLANE_TOLERANCE = 0.25


@wp.func(inline=True)
def apply_scale(v: float, s: float) -> float:
    return v * s


@wp.func(inline=True)
def apply_scale(v: wp.vec3, s: wp.vec3) -> wp.vec3:
    return wp.cw_mul(v, s)


@wp.func(inline=True)
def apply_scale(v: wp.vec4, s: wp.vec4) -> wp.vec4:
    return wp.cw_mul(v, s)


@wp.func(inline=True)
def apply_scale(v: vec16, s: vec16) -> vec16:
    return wp.cw_mul(v, s)


@wp.func(inline=True)
def edge_weight(nc: wp.vec3, plane_c: float, x: wp.vec3, n: wp.vec3, inv_tol: float) -> float:
    """Bilateral weight of neighbour (x, n) for the centre's tangent plane nc . y = plane_c:
    (1 - plane distance / tolerance) * max(0, nc . n)^8; 0 on background."""
    d = wp.max(wp.dot(nc, n), 0.0)
    d = d * d
    d = d * d
    w = wp.max(1.0 - wp.abs(wp.dot(nc, x) - plane_c) * inv_tol, 0.0) * d * d
    return wp.where(x[2] < 0.0, w, 0.0)


@wp.func(inline=True)
def tap_weight(k: int) -> float:
    """Taps -2 and +2 read the same pattern set: half each."""
    return wp.where(wp.abs(k) == 2, 0.5, 1.0)


@wp.func
def blurred(src: wp.array2d(dtype=Any), gb_position: wp.array2d(dtype=wp.vec3), gb_normal: wp.array2d(dtype=wp.vec3),
            inv_tol: float, horizontal: int, row: int, col: int):
    """One pass of the separable blur at (row, col): the edge-weighted mean of taps -2..+2 along the
    row (horizontal != 0) or the column, the ends at half weight (one pattern-set cycle, centred).
    Background pixels keep their value."""
    xc = gb_position[row, col]
    center = src[row, col]
    if xc[2] >= 0.0:
        return center
    nc = gb_normal[row, col]
    plane_c = wp.dot(nc, xc)
    h = src.shape[0]
    w = src.shape[1]
    acc = center  # the centre's own weight is 1
    wsum = float(1.0)
    for k in range(wp.static(-2), wp.static(3)):
        if k != 0:
            j = row
            i = col + k
            if horizontal == 0:
                j = row + k
                i = col
            if j >= 0 and j < h and i >= 0 and i < w:
                wt = edge_weight(nc, plane_c, gb_position[j, i], gb_normal[j, i], inv_tol) * tap_weight(k)
                acc += src[j, i] * wt
                wsum += wt
    return acc * (1.0 / wsum)


@wp.kernel
def blur_pass(row0: int, src: wp.array2d(dtype=Any), gb_position: wp.array2d(dtype=wp.vec3),
              gb_normal: wp.array2d(dtype=wp.vec3), inv_tol: float, horizontal: int, scale: Any,
              out: wp.array2d(dtype=Any)):
    r, col = wp.tid()
    row = row0 + r
    out[row, col] = apply_scale(blurred(src, gb_position, gb_normal, inv_tol, horizontal, row, col), scale)


@wp.kernel
def blur_shade_pass(row0: int, lit: wp.array2d(dtype=wp.vec4), gb_position: wp.array2d(dtype=wp.vec3),
                    gb_normal: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                    face_albedo: wp.array(dtype=wp.vec3), inv_tol: float, out_rgb: wp.array2d(dtype=wp.vec3),
                    out_ao: wp.array2d(dtype=float)):
    # the vertical pass over (shT . L, ao) with shading (paper step 4) in the same kernel, as
    # shading.shade_lit does it, without writing and re-reading the filtered buffer
    r, col = wp.tid()
    row = row0 + r
    v = blurred(lit, gb_position, gb_normal, inv_tol, 0, row, col)
    out_rgb[row, col] = exit_radiance(gb_prim[row, col], face_albedo, wp.vec3(v[0], v[1], v[2]))
    out_ao[row, col] = wp.clamp(v[3], 0.0, 1.0)


@wp.kernel
def blur_shade_ao_pass(row0: int, ao: wp.array2d(dtype=float), gb_position: wp.array2d(dtype=wp.vec3),
                       gb_normal: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                       face_albedo: wp.array(dtype=wp.vec3), inv_tol: float, quadric: Quadric,
                       out_rgb: wp.array2d(dtype=wp.vec3), out_ao: wp.array2d(dtype=float)):
    # the vertical pass over SSAO's ao with its shading, albedo * max(E(n), 0) * ao as
    # shading.shade_ambient_occlusion does it, E the unshadowed irradiance (shading.irradiance_quadric)
    r, col = wp.tid()
    row = row0 + r
    v = blurred(ao, gb_position, gb_normal, inv_tol, 0, row, col)
    e = quadric_irradiance(quadric, gb_normal[row, col])
    out_rgb[row, col] = exit_radiance(gb_prim[row, col], face_albedo, e) * v
    out_ao[row, col] = v


@wp.kernel
def blur_indirect_pass(row0: int, e: wp.array2d(dtype=wp.vec3), gb_position: wp.array2d(dtype=wp.vec3),
                       gb_normal: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                       face_albedo: wp.array(dtype=wp.vec3), inv_tol: float, direct: wp.array2d(dtype=wp.vec3),
                       out_indirect: wp.array2d(dtype=wp.vec3), out_rgb: wp.array2d(dtype=wp.vec3)):
    # the vertical pass over the bounce's gather e with its shading, indirect = albedo x max(e, 0) and
    # rgb = direct + indirect, as indirect.add_indirect does it
    r, col = wp.tid()
    row = row0 + r
    ind = exit_radiance(gb_prim[row, col], face_albedo, blurred(e, gb_position, gb_normal, inv_tol, 0, row, col))
    out_indirect[row, col] = ind
    out_rgb[row, col] = direct[row, col] + ind


@wp.kernel
def scale_sh(row0: int, factors: vec16, src: wp.array2d(dtype=vec16), out: wp.array2d(dtype=vec16)):
    r, col = wp.tid()
    row = row0 + r
    out[row, col] = wp.cw_mul(src[row, col], factors)


# Explicit overloads so the module compiles once for every buffer type it filters; launching the
# overload itself skips the per-launch overload resolution (~20 us of Python each).
BLUR_PASS = {_t: wp.overload(blur_pass, {"src": wp.array2d(dtype=_t), "scale": _t, "out": wp.array2d(dtype=_t)})
             for _t in (wp.float32, wp.vec3, wp.vec4, vec16)}


# The blur across pixel lanes (occlusion.common: "pixel lanes"): on CPU a thread filters `lanes`
# consecutive pixels of a row, every bounds test and the background test turned into a zero weight
# so that the lane loops run in SIMD registers. `blur_pass` is the one-pixel twin (CUDA, and the
# tests' reference). The buffers are float views (H, W, channels). Figure1 1280x720, fused frame:
# both passes and the shading 36 -> 23 ms.
def _make_blur_lanes(lanes: int, channels: int, shade: str, sparse: bool = False) -> wp.Kernel:
    """One pass over a `channels`-float buffer. `shade` "lit" (channels 4: irradiance, ao) is the
    vertical pass that shades as ``blur_shade_pass`` does, "ao" (channels 1) as ``blur_shade_ao_pass``
    does; both write (rgb, ao). "indirect" (channels 3: the bounce's gather e) is the vertical pass
    that shades as ``blur_indirect_pass`` does, writing indirect to `out` and `addend` + indirect to
    `out_sum`. "" writes the blurred buffer. `sparse`: the kernel runs on the lane groups listed in
    `items` only (``launch_items``); the caller fills `out` with 0 and `out_sum` with `addend` first,
    the other groups' values exactly, their taps reading only 0: the bounce's e is 0 wherever nothing
    occluded (figure1 1280x720: two thirds of the groups). Else `items` is not read."""
    Acc = wp.types.matrix(shape=(channels, lanes), dtype=wp.float32)
    Centre = wp.types.matrix(shape=(7, lanes), dtype=wp.float32)  # x, n, n . x
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Scale = wp.types.vector(length=channels, dtype=wp.float32)
    Shaded = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)  # rgb, ao

    def blur_lanes(row0: int, items: wp.array(dtype=wp.int32), ngroups: int, src: wp.array3d(dtype=float),
                   gb_position: wp.array3d(dtype=float), gb_normal: wp.array3d(dtype=float),
                   gb_prim: wp.array2d(dtype=wp.int32), face_albedo: wp.array2d(dtype=float), inv_tol: float,
                   horizontal: int, scale: Scale, quadric: Quadric, addend: wp.array3d(dtype=float),
                   out: wp.array3d(dtype=float), out_ao: wp.array2d(dtype=float), out_sum: wp.array3d(dtype=float)):
        r, group = wp.tid()
        row = row0 + r
        if wp.static(sparse):  # thread r takes the listed group items[row0 + r] (row * ngroups + group)
            row = items[row0 + r] // ngroups
            group = items[row0 + r] - row * ngroups
        c0 = group * wp.static(lanes)
        h = src.shape[0]
        w = src.shape[1]
        ctr = Centre()
        acc = Acc()
        wsum = Lanes()
        j = int(0)
        while j < wp.static(lanes):
            c = wp.min(c0 + j, w - 1)
            x = wp.vec3(gb_position[row, c, 0], gb_position[row, c, 1], gb_position[row, c, 2])
            n = wp.vec3(gb_normal[row, c, 0], gb_normal[row, c, 1], gb_normal[row, c, 2])
            ctr[0, j] = x[0]
            ctr[1, j] = x[1]
            ctr[2, j] = x[2]
            ctr[3, j] = n[0]
            ctr[4, j] = n[1]
            ctr[5, j] = n[2]
            ctr[6, j] = wp.dot(n, x)
            for ch in range(wp.static(channels)):
                acc[ch, j] = src[row, c, ch]  # the centre's own weight is 1
            wsum[j] = 1.0
            j += 1
        dr = wp.where(horizontal != 0, 0, 1)
        dc = 1 - dr
        for k in range(wp.static(-2), wp.static(3)):
            # k is a constant of the unrolled loop: a wp.static(k != 0) would make every process
            # generate this module's code to hash it (~170 ms; tests/test_module_hash.py)
            if k != 0:
                j = int(0)
                while j < wp.static(lanes):
                    tr = row + k * dr
                    tc = wp.min(c0 + j, w - 1) + k * dc
                    inside = tr >= 0 and tr < h and tc >= 0 and tc < w and ctr[2, j] < 0.0
                    tr = wp.clamp(tr, 0, h - 1)
                    tc = wp.clamp(tc, 0, w - 1)
                    x = wp.vec3(gb_position[tr, tc, 0], gb_position[tr, tc, 1], gb_position[tr, tc, 2])
                    n = wp.vec3(gb_normal[tr, tc, 0], gb_normal[tr, tc, 1], gb_normal[tr, tc, 2])
                    wt = wp.where(inside, edge_weight(wp.vec3(ctr[3, j], ctr[4, j], ctr[5, j]), ctr[6, j], x, n,
                                                      inv_tol), 0.0) * tap_weight(k)
                    for ch in range(wp.static(channels)):
                        acc[ch, j] += src[tr, tc, ch] * wt
                    wsum[j] += wt
                    j += 1
        j = int(0)
        while j < wp.static(lanes):
            inv = 1.0 / wsum[j]
            for ch in range(wp.static(channels)):
                acc[ch, j] = acc[ch, j] * inv * scale[ch]
            j += 1
        if wp.static(shade != ""):
            # shade into registers first, branch-free (pixel_albedo's branch, and a select of whole vectors,
            # would keep the loop scalar), so that it runs in SIMD registers too; the stores follow
            rgba = Shaded()
            j = int(0)
            while j < wp.static(lanes):
                prim = gb_prim[row, wp.min(c0 + j, w - 1)]
                p = wp.max(prim, 0)
                seen = wp.where(prim >= 0, 1.0, 0.0)
                a = acc[0, j]  # "ao": the filtered ao
                if wp.static(shade == "lit"):
                    a = wp.clamp(acc[3, j], 0.0, 1.0)
                for ch in range(3):
                    if wp.static(shade == "ao"):
                        e = quadric_channel(quadric, ch, ctr[3, j], ctr[4, j], ctr[5, j]) * a
                    else:  # "lit": the filtered irradiance; "indirect": the filtered gather
                        e = acc[ch, j]
                    rgba[ch, j] = face_albedo[p, ch] * seen * wp.max(e, 0.0)
                rgba[3, j] = a
                j += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < w:
                if wp.static(shade == "indirect"):
                    for ch in range(3):
                        out[row, col, ch] = rgba[ch, j]
                        out_sum[row, col, ch] = addend[row, col, ch] + rgba[ch, j]
                elif wp.static(shade != ""):
                    out[row, col, 0] = rgba[0, j]
                    out[row, col, 1] = rgba[1, j]
                    out[row, col, 2] = rgba[2, j]
                    out_ao[row, col] = rgba[3, j]
                else:
                    for ch in range(wp.static(channels)):
                        out[row, col, ch] = acc[ch, j]
            j += 1

    module = lane_module(__name__, lanes, SIMD_OPTIONS)
    key = f"blur_lanes_{lanes}_{channels}{'_' + shade if shade else ''}{'_sparse' if sparse else ''}"
    return wp.Kernel(blur_lanes, key=key, module=wp.get_module(module))


@functools.cache
def blur_lanes_kernels(lanes: int) -> dict:
    """The blur kernels for `lanes` pixel lanes, keyed (channels, shade, sparse), made on first use,
    every variant of a lane count at once so that its module compiles once with all of them."""
    return {(c, shade, sparse): _make_blur_lanes(lanes, c, shade, sparse)
            for c, shade, sparse in ((1, "", False), (3, "", False), (4, "", False), (16, "", False),
                                     (4, "lit", False), (1, "ao", False), (3, "", True), (3, "indirect", False),
                                     (3, "indirect", True))}


def _channels(dtype) -> int:
    return 1 if dtype == wp.float32 else dtype._length_


def _float_view(a: wp.array) -> wp.array:
    """(H, W, channels) float view of a per-pixel buffer, the lanes kernels' layout."""
    return a.reshape((*a.shape, 1)) if a.dtype == wp.float32 else a.view(float)


def _blur_lanes(lanes: int, src: wp.array, gbuffer: GBuffer, inv_tol: float, horizontal: int, scale,
                out: wp.array, shade: str = "", out_ao: wp.array | None = None, quadric: Quadric | None = None,
                items: wp.array | None = None, addend: wp.array | None = None, out_sum: wp.array | None = None) -> None:
    """One pass of the lane blur; with `items` (``parallel.nonzero_items``) over the listed lane groups only."""
    channels = _channels(src.dtype)
    scale_vec = wp.types.vector(length=channels, dtype=wp.float32)(
        *([scale] if channels == 1 else [scale[i] for i in range(channels)]))
    if out_ao is None:
        out_ao = buffers.empty((1, 1), float, src.device)  # written by the shading variants only
    if out_sum is None:  # read and written by the bounce's variant only
        addend = out_sum = buffers.empty((1, 1), wp.vec3, src.device)
    albedo = gbuffer.face_albedo
    if albedo.shape[0] == 0:  # the shading lanes read entry 0 for empty pixels (weighted 0): there must be one
        albedo = wp.zeros(1, dtype=wp.vec3, device=src.device)
    inputs = [_float_view(src), gbuffer.position.view(float), gbuffer.sh_normal.view(float), gbuffer.prim_index,
              albedo.view(float), inv_tol, horizontal, scale_vec, Quadric() if quadric is None else quadric,
              _float_view(addend), _float_view(out), out_ao, _float_view(out_sum)]
    if items is None:
        launch_rows(blur_lanes_kernels(lanes)[channels, shade, False], gbuffer.shape,
                    [buffers.placeholder(1, wp.int32, src.device), 0, *inputs], src.device, lanes)
    else:
        launch_items(blur_lanes_kernels(lanes)[channels, shade, True], items, [-(-gbuffer.shape[1] // lanes), *inputs],
                     src.device, lanes)


def lowpass_vector(bands: int, sigma_rad: float) -> vec16:
    f = np.zeros(16, np.float32)
    f[: bands * bands] = lowpass_factors(bands, sigma_rad)
    return vec16(*f)


def _unit(dtype):
    return {wp.float32: 1.0, wp.vec3: wp.vec3(1.0, 1.0, 1.0), wp.vec4: wp.vec4(1.0, 1.0, 1.0, 1.0),
            vec16: vec16(*([1.0] * 16))}[dtype]


def _inv_tolerance(radius: float) -> float:
    return float(1.0 / (PLANE_TOLERANCE * radius)) if math.isfinite(radius) else 1.0e-30


def deinterleave(src: wp.array, gbuffer: GBuffer, radius: float, scale=None) -> wp.array:
    """Geometry-aware 4x4 blur of a per-pixel buffer (float, vec3, vec4 or vec16); returns a new array.
    `scale` (same type as the elements, e.g. ``lowpass_vector``) multiplies the result."""
    device = src.device
    ensure_loaded(__name__, device)
    tmp = buffers.empty(src.shape, src.dtype, src.device)
    out = buffers.empty(src.shape, src.dtype, src.device)
    unit = _unit(src.dtype)
    lanes = pixel_lanes(device)
    if lanes > 1:
        inv_tol = _inv_tolerance(radius)
        _blur_lanes(lanes, src, gbuffer, inv_tol, 1, unit, tmp)
        _blur_lanes(lanes, tmp, gbuffer, inv_tol, 0, unit if scale is None else scale, out)
        return out
    common = [gbuffer.position, gbuffer.sh_normal, _inv_tolerance(radius)]
    kernel = BLUR_PASS[src.dtype]
    launch_rows(kernel, gbuffer.shape, [src, *common, 1, unit, tmp], device)
    launch_rows(kernel, gbuffer.shape, [tmp, *common, 0, unit if scale is None else scale, out], device)
    return out


def deinterleave_shade(lit: wp.array, gbuffer: GBuffer, radius: float) -> tuple[wp.array, wp.array]:
    """``deinterleave`` of the fused SSSHO output (shT . L, ao) followed by ``shading.shade_fused``,
    the second blur pass and the shading in one kernel: (rgb, ao), equal to the two stages in turn."""
    device = lit.device
    ensure_loaded(__name__, device)
    inv_tol = _inv_tolerance(radius)
    tmp = buffers.empty(lit.shape, lit.dtype, device)
    rgb = buffers.empty(lit.shape, wp.vec3, device)
    ao = buffers.empty(lit.shape, float, device)
    lanes = pixel_lanes(device)
    if lanes > 1:
        _blur_lanes(lanes, lit, gbuffer, inv_tol, 1, _unit(lit.dtype), tmp)
        _blur_lanes(lanes, tmp, gbuffer, inv_tol, 0, _unit(lit.dtype), rgb, shade="lit", out_ao=ao)
        return rgb, ao
    launch_rows(BLUR_PASS[wp.vec4], gbuffer.shape,
                [lit, gbuffer.position, gbuffer.sh_normal, inv_tol, 1, _unit(lit.dtype), tmp], device)
    launch_rows(blur_shade_pass, gbuffer.shape, [tmp, gbuffer.position, gbuffer.sh_normal, gbuffer.prim_index,
                                                 gbuffer.face_albedo, inv_tol, rgb, ao], device)
    return rgb, ao


def deinterleave_shade_ao(ao: wp.array, gbuffer: GBuffer, radius: float, quadric: Quadric) -> tuple[wp.array, wp.array]:
    """``deinterleave`` of SSAO's ao followed by ``shading.shade_ambient_occlusion``, the second blur
    pass and the shading in one kernel (as ``deinterleave_shade`` for SSSHO): (rgb, filtered ao).
    `quadric`: ``shading.irradiance_quadric`` of the camera-space lighting."""
    device = ao.device
    ensure_loaded(__name__, device)
    inv_tol = _inv_tolerance(radius)
    tmp = buffers.empty(ao.shape, float, device)
    rgb = buffers.empty(ao.shape, wp.vec3, device)
    out_ao = buffers.empty(ao.shape, float, device)
    lanes = pixel_lanes(device)
    if lanes > 1:
        _blur_lanes(lanes, ao, gbuffer, inv_tol, 1, 1.0, tmp)
        _blur_lanes(lanes, tmp, gbuffer, inv_tol, 0, 1.0, rgb, shade="ao", out_ao=out_ao, quadric=quadric)
        return rgb, out_ao
    launch_rows(BLUR_PASS[wp.float32], gbuffer.shape, [ao, gbuffer.position, gbuffer.sh_normal, inv_tol, 1, 1.0, tmp],
                device)
    launch_rows(blur_shade_ao_pass, gbuffer.shape, [tmp, gbuffer.position, gbuffer.sh_normal, gbuffer.prim_index,
                                                    gbuffer.face_albedo, inv_tol, quadric, rgb, out_ao], device)
    return rgb, out_ao


def deinterleave_indirect(e: wp.array, gbuffer: GBuffer, radius: float, direct: wp.array,
                          groups: wp.array | None = None) -> tuple[wp.array, wp.array]:
    """``deinterleave`` of the bounce's gather e (vec3) followed by ``indirect.add_indirect``, the second
    blur pass and the shading in one kernel: (indirect, rgb = direct + indirect), equal to the two
    stages in turn. `groups` (``indirect.gather_groups``'s, for this device's lane count): on CPU the
    passes run on the lane groups whose taps can read a nonzero e only (``_make_blur_lanes``)."""
    device = e.device
    ensure_loaded(__name__, device)
    inv_tol = _inv_tolerance(radius)
    tmp = buffers.empty(e.shape, wp.vec3, device)
    indirect = buffers.empty(e.shape, wp.vec3, device)
    rgb = buffers.empty(e.shape, wp.vec3, device)
    lanes = pixel_lanes(device)
    unit = _unit(wp.vec3)
    if lanes > 1:
        along = across = None
        if groups is not None:
            # a tap reaches 2 pixels: the groups beside a marked one, and after the horizontal pass
            # the rows within 2 of those
            along, across = nonzero_items(groups, (0, 1)), nonzero_items(groups, (2, 1))
            tmp.zero_()  # what the groups left out would write (``_make_blur_lanes``)
            indirect.zero_()
            wp.copy(rgb, direct)
        _blur_lanes(lanes, e, gbuffer, inv_tol, 1, unit, tmp, items=along)
        _blur_lanes(lanes, tmp, gbuffer, inv_tol, 0, unit, indirect, shade="indirect", items=across, addend=direct,
                    out_sum=rgb)
        return indirect, rgb
    launch_rows(BLUR_PASS[wp.vec3], gbuffer.shape, [e, gbuffer.position, gbuffer.sh_normal, inv_tol, 1, unit, tmp],
                device)
    launch_rows(blur_indirect_pass, gbuffer.shape, [tmp, gbuffer.position, gbuffer.sh_normal, gbuffer.prim_index,
                                                    gbuffer.face_albedo, inv_tol, direct, indirect, rgb], device)
    return indirect, rgb


def sh_lowpass(src: wp.array, bands: int, sigma_rad: float) -> wp.array:
    """Scale each SH band by the Gaussian's zonal factor; sigma 0 returns `src` unchanged."""
    if sigma_rad <= 0.0:
        return src
    device = src.device
    ensure_loaded(__name__, device)
    out = buffers.empty(src.shape, src.dtype, src.device)
    launch_rows(scale_sh, src.shape, [lowpass_vector(bands, sigma_rad), src, out], device)
    return out
