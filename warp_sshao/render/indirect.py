"""The screen-space one bounce (``Settings.indirect`` "on" for ssdo, sshao and vbao; docs/method.md,
"Indirect light").

Definition (the one the ray-traced truth integrates): indirect(x) = albedo(x) / pi x the integral, over
the directions w whose first hit y lies within R, of Lo(y) max(0, n.w) dw, with Lo(y) the direct exit
radiance leaving y (Lambertian, so the same towards every x).

Two passes. The direct pass (the method's own sampling kernel, with ``Frame.record_steps``) marks, per
pixel, the samples or slice-walk steps that found occlusion (``OcclusionResult.steps``: one bit each,
one uint32 per pixel at the defaults). After the direct image is shaded, the gather replays only
the marked ones (the same pattern, so the same sample points and walk), reads Lo at the G-buffer
pixel each lands on from that direct image (albedo x its direct shading), and adds it with the
cosine weight that the sample or step takes off ao, so with Lo = 1 on every sender the gathered
e = (1/pi) int Lo cos is 1 - ao (tested):
  points  (ssdo, sshao --visibility points): e = sum over occluded samples i of c_i Lo(y_i),
          c_i = cos_i / sum_j cos_j (``common``'s normalised weights);
  horizon (sshao --visibility horizon): per slice and side, a step that raises the horizon covers the
          arc between the old and the new horizon and gives it its Lo;
  bitmask (sshao --visibility bitmask, vbao): a step gives its Lo to the sectors it newly covers (the
          visibility bitmask's indirect term).
  Slice arcs [a, b] weigh (1/S) (G(b) - G(a)), G(th) = int_0^th (n.w) |sin t| dt (``arc_weight``): the
  slice measure of ``horizon``, in which (1/pi) int f dw is (1/S) sum over slices of int f |sin th| dth.
  A step that raises no horizon or covers no new sector changes neither, so replaying the marked
  steps alone, in walk order, rebuilds the horizons and masks each of them saw.
A sender whose shading normal faces away from x (n_y . (x - y) <= 0) shows x its unlit back: its
piece stays occluded and adds nothing.

e is RGB (three floats per pixel), not SH radiance: the receiver is Lambertian and shaded with the
normal the gather used, so SH would only be dotted back with the same clamped cosine (9 x 3 floats
through the blur for the same image). e is blurred by the geometry-aware ``filtering.deinterleave``
and multiplied by the receiver's albedo after the blur (``shade_indirect``), so albedo edges stay sharp.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from ..runtime import buffers
from ..runtime.parallel import FMA_OPTIONS, ensure_loaded, launch_rows
from ..sampling import tangent_frame
from ..settings import Settings
from .occlusion.common import (
    Frame,
    OcclusionParams,
    OcclusionResult,
    derive_params,
    sample_rows,
    seeded_pattern,
)
from .occlusion.horizon import (
    FSECTORS,
    HALF_PI,
    PI,
    SECTOR_COS,
    SECTOR_SIN,
    HorizonParams,
    exits_of,
    fast_atan2,
    horizon_params,
    horizon_rows,
    occluder_bits,
)
from .raster import GBuffer, pixel_albedo

wp.set_module_options(FMA_OPTIONS)



@wp.func
def pixel_of(p: OcclusionParams, fc: float, fr: float) -> int:
    """Flat index of the pixel holding screen position (fc, fr), clamped as ``occluded_at`` reads it."""
    ic = int(wp.min(wp.where(fc > 0.0, fc, 0.0), p.fwidth - 1.0))
    ir = int(wp.min(wp.where(fr > 0.0, fr, 0.0), p.fheight - 1.0))
    return ir * p.width + ic


@wp.func
def sender_radiance(x: wp.vec3, k: int, gb_position: wp.array(dtype=wp.vec3), gb_normal: wp.array(dtype=wp.vec3),
                    direct: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """Lo of the G-buffer pixel k towards x: its direct exit radiance, 0 where its normal faces away from x."""
    y = gb_position[k]
    return wp.where(wp.dot(gb_normal[k], x - y) > 0.0, direct[k], wp.vec3(0.0))


@wp.func
def arc_weight(th: float, c: float, s: float, nv: float, nd: float) -> float:
    """G(th) = int_0^th (nv cos t + nd sin t) |sin t| dt for th in [-pi, pi], c and s its cosine and
    sine; beyond +-pi G is held at its value there (where it meets itself): no weight behind the eye."""
    out = wp.abs(th) > PI
    t = wp.where(out, wp.sign(th) * PI, th)
    cc = wp.where(out, -1.0, c)
    ss = wp.where(out, 0.0, s)
    return wp.sign(t) * (0.5 * nv * ss * ss + nd * (0.5 * t - 0.5 * ss * cc))


@wp.func
def sector_edge_weight(i: int, base: float, cb: float, sb: float, nv: float, nd: float) -> float:
    """G at the start of sector i (angle base + i pi / 32; cb, sb the cosine and sine of base)."""
    c = cb * SECTOR_COS[i] - sb * SECTOR_SIN[i]
    s = sb * SECTOR_COS[i] + cb * SECTOR_SIN[i]
    return arc_weight(base + float(i) * (PI / FSECTORS), c, s, nv, nd)


@wp.func
def points_gathered(p: OcclusionParams, row: int, col: int, gb_position: wp.array2d(dtype=wp.vec3),
                    gb_normal: wp.array2d(dtype=wp.vec3), flat_position: wp.array(dtype=wp.vec3),
                    flat_normal: wp.array(dtype=wp.vec3), direct: wp.array(dtype=wp.vec3),
                    pattern: wp.array2d(dtype=wp.vec4), interleave: int, steps: wp.array3d(dtype=wp.uint32)) -> wp.vec3:
    """e of pixel (row, col) from its occluded samples; pattern[set, i] = (tangent-frame offset of sample
    i in units of R, c_i)."""
    e = wp.vec3(0.0)
    x = gb_position[row, col]
    f = tangent_frame(gb_normal[row, col])
    s = wp.where(interleave != 0, (row % 4) * 4 + col % 4, 0)
    for wd in range(steps.shape[2]):
        m = steps[row, col, wd]
        while m != wp.uint32(0):
            rest = m & (m - wp.uint32(1))
            q = pattern[s, wd * 32 + int(wp.bit_count((m ^ rest) - wp.uint32(1)))]
            m = rest
            sp = x + f * wp.vec3(q[0], q[1], q[2]) * p.radius
            ds = -sp[2]
            k = pixel_of(p, p.sx * sp[0] / ds + p.half_width, p.half_height - p.sy * sp[1] / ds)
            e += q[3] * sender_radiance(x, k, flat_position, flat_normal, direct)
    return e


@wp.func
def slices_gathered(p: OcclusionParams, h: HorizonParams, bitmask: int, row: int, col: int,
                    gb_position: wp.array2d(dtype=wp.vec3), gb_normal: wp.array2d(dtype=wp.vec3),
                    planes: wp.array2d(dtype=float), exits: wp.array(dtype=float), flat_position: wp.array(dtype=wp.vec3),
                    flat_normal: wp.array(dtype=wp.vec3), direct: wp.array(dtype=wp.vec3),
                    pattern: wp.array2d(dtype=wp.vec3), interleave: int, steps: wp.array3d(dtype=wp.uint32)) -> wp.vec3:
    """e of pixel (row, col): ``horizon``'s slice walk replayed at its marked steps (bit (slice * steps +
    step) * 2 + side), bitmask (1) or horizon (0) visibility; pattern[set, slice * steps + step] =
    (cos phi, sin phi, step fraction)."""
    e = wp.vec3(0.0)
    x = gb_position[row, col]
    n = gb_normal[row, col]
    xn = wp.max(wp.length(x), 1.0e-30)
    ax = x / xn
    fv = tangent_frame(-ax)
    e1 = wp.vec3(fv[0, 0], fv[1, 0], fv[2, 0])
    e2 = wp.vec3(fv[0, 1], fv[1, 1], fv[2, 1])
    rr = p.radius / xn
    tmax = wp.where(rr < 1.0, wp.min(rr / wp.sqrt(wp.max(1.0 - rr * rr, 1.0e-12)), h.t_cap), h.t_cap)
    r2 = p.radius * p.radius
    s = wp.where(interleave != 0, (row % 4) * 4 + col % 4, 0)
    # the current slice's walk (``horizon``): screen map, normal in the slice, walk lengths
    cur_sl = int(-1)
    d0 = float(0.0)
    d1 = float(0.0)
    u0 = float(0.0)
    u1 = float(0.0)
    v0 = float(0.0)
    v1 = float(0.0)
    nv = float(0.0)
    nd = float(0.0)
    npl = float(1.0)
    tp = float(0.0)
    tm = float(0.0)
    base = float(0.0)  # bitmask: sector 0 starts at g - pi/2, g the normal's angle in the slice
    cb = float(0.0)
    sb = float(0.0)
    mask = wp.uint32(0)
    hor0 = float(0.0)  # horizon: the two sides' horizon cosines
    hor1 = float(0.0)
    for wd in range(steps.shape[2]):
        m = steps[row, col, wd]
        while m != wp.uint32(0):
            rest = m & (m - wp.uint32(1))
            b = wd * 32 + int(wp.bit_count((m ^ rest) - wp.uint32(1)))
            m = rest
            sl = b // (2 * h.steps)
            k = (b // 2) % h.steps
            side = b % 2
            if sl != cur_sl:
                cur_sl = sl
                pt0 = pattern[s, sl * h.steps]
                d = pt0[0] * e1 + pt0[1] * e2
                d0 = -ax[2]
                d1 = -d[2]
                u0 = p.sx * ax[0] + p.half_width * d0
                u1 = p.sx * d[0] + p.half_width * d1
                v0 = p.half_height * d0 - p.sy * ax[1]
                v1 = p.half_height * d1 - p.sy * d[1]
                nv = -wp.dot(n, ax)
                nd = wp.dot(n, d)
                npl = wp.max(wp.sqrt(nv * nv + nd * nd), 1.0e-30)
                tp = tmax
                tm = tmax
                for bd in range(5):
                    num = float(0.0)
                    den = float(1.0)
                    if bd < 2:
                        num = float(bd) * p.fwidth * d0 - u0
                        den = u1 - float(bd) * p.fwidth * d1
                    elif bd < 4:
                        num = float(bd - 2) * p.fheight * d0 - v0
                        den = v1 - float(bd - 2) * p.fheight * d1
                    else:
                        num = -d0
                        den = d1
                    tb = num / wp.where(den != 0.0, den, 1.0e-30)
                    tp = wp.where(tb > 0.0, wp.min(tp, tb), tp)
                    tm = wp.where(tb < 0.0, wp.min(tm, -tb), tm)
                base = fast_atan2(nd, nv) - HALF_PI
                cb = nd / npl
                sb = -nv / npl
                mask = wp.uint32(0)
                hor0 = -nd / npl
                hor1 = nd / npl
            sgn = float(1 - 2 * side)
            t = sgn * wp.where(side == 0, tp, tm) * pattern[s, sl * h.steps + k][2]
            de = d0 + d1 * t
            fc = (u0 + u1 * t) / de
            fr = (v0 + v1 * t) / de
            on_screen = de > 0.0 and fc >= 0.0 and fr >= 0.0 and fc < p.fwidth and fr < p.fheight
            kk = pixel_of(p, fc, fr)
            ic = kk % p.width
            ir = kk // p.width
            inv0 = planes[kk, 0]
            ig = inv0 + planes[kk, 1] * (fc - float(ic) - 0.5) + planes[kk, 2] * (fr - float(ir) - 0.5)
            ig = wp.where(ig > 0.0, ig, inv0)
            ok = on_screen and inv0 > 0.0
            qs = wp.where(ok, ig * de, 1.0)
            u = 1.0 + p.bias * ig
            w = float(0.0)
            if bitmask != 0:
                bits = occluder_bits(ok, u, ig, exits[kk * h.use_exit], h.thickness, qs, xn, t, r2, base)
                if bits != wp.uint32(0):
                    fresh = bits & ~mask
                    mask = mask | bits
                    while fresh != wp.uint32(0):  # per run of new sectors [lo, end): G(end) - G(lo)
                        low = fresh & (~fresh + wp.uint32(1))
                        carry = fresh + low  # the run cleared, the bit just past it set (lost past bit 31)
                        past = carry & ~fresh
                        lo = int(wp.bit_count(low - wp.uint32(1)))
                        end = wp.where(past != wp.uint32(0), int(wp.bit_count(past - wp.uint32(1))), 32)
                        w += (sector_edge_weight(end, base, cb, sb, nv, nd)
                              - sector_edge_weight(lo, base, cb, sb, nv, nd))
                        fresh = fresh & carry
            else:
                fa = xn * qs - u
                fb = t * u
                rho = wp.sqrt(wp.max(fa * fa + fb * fb, 1.0e-30))
                ok = ok and rho < p.radius * qs
                hc = fa / rho
                if h.inv_falloff > 0.0:
                    lim = wp.where(side == 0, -nd / npl, nd / npl)
                    hc = lim + (hc - lim) * wp.clamp((p.radius * qs - rho) * h.inv_falloff / qs, 0.0, 1.0)
                cur = wp.where(side == 0, hor0, hor1)
                if ok and hc > cur:
                    # the arc between the old and the new horizon, on this side's half (th of sign sgn)
                    s_old = sgn * wp.sqrt(wp.max(1.0 - cur * cur, 0.0))
                    s_new = sgn * wp.sqrt(wp.max(1.0 - hc * hc, 0.0))
                    w = sgn * (arc_weight(fast_atan2(s_old, cur), cur, s_old, nv, nd)
                               - arc_weight(fast_atan2(s_new, hc), hc, s_new, nv, nd))
                    if side == 0:
                        hor0 = hc
                    else:
                        hor1 = hc
            if w != 0.0:
                e += (w * h.inv_slices) * sender_radiance(x, kk, flat_position, flat_normal, direct)
    return e


@wp.func
def marked_steps(steps: wp.array3d(dtype=wp.uint32), row: int, col: int) -> wp.uint32:
    m = wp.uint32(0)
    for wd in range(steps.shape[2]):
        m = m | steps[row, col, wd]
    return m


# The kernels only test a pixel's step bits and call the gather for the pixels that found occlusion
# (figure1 640x360, bitmask defaults: 40% of the covered pixels, 0.6 marked steps per covered
# pixel); a thread takes PIXELS_PER_THREAD pixels of a row, which spreads the per-thread cost of a
# launch (the kernel arguments are copied per thread) over them.
PIXELS_PER_THREAD = wp.constant(8)
@wp.kernel
def gather_points(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3),
                  gb_normal: wp.array2d(dtype=wp.vec3), flat_position: wp.array(dtype=wp.vec3),
                  flat_normal: wp.array(dtype=wp.vec3), direct: wp.array(dtype=wp.vec3),
                  pattern: wp.array2d(dtype=wp.vec4), interleave: int, steps: wp.array3d(dtype=wp.uint32),
                  out_e: wp.array2d(dtype=wp.vec3)):
    r, group = wp.tid()
    row = row0 + r
    for j in range(PIXELS_PER_THREAD):
        col = group * PIXELS_PER_THREAD + j
        if col < p.width:
            e = wp.vec3(0.0)
            # nothing to gather where no sample was occluded, nor on background (whose lanes a group may walk)
            if marked_steps(steps, row, col) != wp.uint32(0) and gb_position[row, col][2] < 0.0:
                e = points_gathered(p, row, col, gb_position, gb_normal, flat_position, flat_normal, direct,
                                    pattern, interleave, steps)
            out_e[row, col] = e


@wp.kernel
def gather_slices(row0: int, p: OcclusionParams, h: HorizonParams, bitmask: int,
                  gb_position: wp.array2d(dtype=wp.vec3), gb_normal: wp.array2d(dtype=wp.vec3),
                  planes: wp.array2d(dtype=float), exits: wp.array(dtype=float),
                  flat_position: wp.array(dtype=wp.vec3), flat_normal: wp.array(dtype=wp.vec3),
                  direct: wp.array(dtype=wp.vec3), pattern: wp.array2d(dtype=wp.vec3), interleave: int,
                  steps: wp.array3d(dtype=wp.uint32), out_e: wp.array2d(dtype=wp.vec3)):
    r, group = wp.tid()
    row = row0 + r
    for j in range(PIXELS_PER_THREAD):
        col = group * PIXELS_PER_THREAD + j
        if col < p.width:
            e = wp.vec3(0.0)
            if marked_steps(steps, row, col) != wp.uint32(0) and gb_position[row, col][2] < 0.0:
                e = slices_gathered(p, h, bitmask, row, col, gb_position, gb_normal, planes, exits, flat_position,
                                    flat_normal, direct, pattern, interleave, steps)
            out_e[row, col] = e


@wp.kernel
def shade_indirect(row0: int, e: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                   face_albedo: wp.array(dtype=wp.vec3), direct: wp.array2d(dtype=wp.vec3),
                   out_indirect: wp.array2d(dtype=wp.vec3), out_rgb: wp.array2d(dtype=wp.vec3)):
    """indirect = albedo x max(e, 0), e the (blurred) gather; rgb = direct + indirect."""
    r, col = wp.tid()
    row = row0 + r
    ind = wp.cw_mul(pixel_albedo(gb_prim[row, col], face_albedo), wp.max(e[row, col], wp.vec3(0.0)))
    out_indirect[row, col] = ind
    out_rgb[row, col] = direct[row, col] + ind


def visibility_of(settings: Settings) -> str:
    """The gather's visibility: the one the method's direct pass estimates with."""
    if settings.method == "ssdo":
        return "points"
    if settings.method == "vbao":
        return "bitmask"
    return settings.visibility


def point_table(settings: Settings, device) -> wp.array:
    """(sets, N) vec4 (tangent-frame offset in units of R, normalised cosine weight c_i): the direct
    pass's seeded pattern (one set without interleave)."""
    rows = sample_rows(seeded_pattern(settings))
    tab = np.stack([rows["ox"], rows["oy"], rows["oz"], rows["c"]], -1)
    return wp.array(np.ascontiguousarray(tab if settings.interleave else tab[:1], np.float32), dtype=wp.vec4,
                    device=device)


def slice_table(settings: Settings, device) -> wp.array:
    rows = horizon_rows(settings)  # (3, 16, S K)
    tab = np.moveaxis(rows, 0, -1)
    return wp.array(np.ascontiguousarray(tab if settings.interleave else tab[:1], np.float32), dtype=wp.vec3,
                    device=device)


def gather(gbuffer: GBuffer, frame: Frame, settings: Settings, direct: wp.array, sampled: OcclusionResult) -> wp.array:
    """(H, W) vec3 e = (1/pi) int over occluded directions of Lo cos, Lo read from `direct` (the frame's
    direct exit radiance), before the blur and the receiver's albedo. `sampled`: the direct pass's
    result with these settings and ``Frame.record_steps`` (its ``steps``). A new array; inputs untouched."""
    if sampled.steps is None:
        raise ValueError("the bounce needs the direct pass's recorded steps (Frame.record_steps)")
    device = gbuffer.device
    ensure_loaded(__name__, device)
    params = derive_params(settings, frame)
    shape = gbuffer.shape
    out = buffers.empty(shape, wp.vec3, device)
    n = shape[0] * shape[1]
    flat = [gbuffer.position.reshape(n), gbuffer.sh_normal.reshape(n), direct.reshape(n)]
    visibility = visibility_of(settings)
    if visibility == "points":
        launch_rows(gather_points, shape, [params, gbuffer.position, gbuffer.sh_normal, *flat,
                                           point_table(settings, device), int(settings.interleave), sampled.steps,
                                           out], device, PIXELS_PER_THREAD)
    else:
        launch_rows(gather_slices, shape,
                    [params, horizon_params(settings, frame, params), int(visibility == "bitmask"),
                     gbuffer.position, gbuffer.sh_normal,
                     gbuffer.plane, exits_of(gbuffer, settings, visibility == "bitmask"), *flat,
                     slice_table(settings, device), int(settings.interleave), sampled.steps, out], device,
                    PIXELS_PER_THREAD)
    return out


def add_indirect(e: wp.array, gbuffer: GBuffer, direct: wp.array) -> tuple[wp.array, wp.array]:
    """(indirect, rgb): the receiver's albedo times the (filtered) gather, and direct + indirect."""
    device = e.device
    ensure_loaded(__name__, device)
    indirect = buffers.empty(gbuffer.shape, wp.vec3, device)
    rgb = buffers.empty(gbuffer.shape, wp.vec3, device)
    launch_rows(shade_indirect, gbuffer.shape, [e, gbuffer.prim_index, gbuffer.face_albedo, direct, indirect, rgb], device)
    return indirect, rgb

