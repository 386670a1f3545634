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
and multiplied by the receiver's albedo after the blur, so albedo edges stay sharp: the blur's second
pass does it and adds the direct light (``filtering.deinterleave_indirect``; ``add_indirect`` without
the blur).

Cost. Marked samples and steps are sparse (figure1 640x360, 16 points / bitmask 1 x 8: 33% / 24% of
the covered pixels and 34% / 33% of the 16-pixel lane groups mark any; 0.95 samples / 0.64 steps per
covered pixel). A pre-pass flags the lane groups with a mark (``mark_groups``); on CPU the gather
runs one thread per flagged group only, and so do the blur's passes on the groups its taps reach
(``filtering.deinterleave_indirect``). In a group the work is split by kind (``_make_gatherers``):
where a sample or step lands and the depth test in every lane (SIMD), the G-buffer reads in a plain
loop over the lanes that marked it. Against one pixel per thread (8 pixels a thread, a
data-dependent loop over each pixel's own bits), figure1 1280x720, one thread, in-process A/B:
points 0.74x, bitmask 0.52x, horizon 0.52x.
"""
# no ``from __future__ import annotations``: Warp evaluates the lane kernels' annotations, which name
# types local to ``_make_gatherers``
import functools

import numpy as np
import warp as wp

from ..runtime import buffers
from ..runtime.parallel import (
    FMA_OPTIONS,
    SIMD_OPTIONS,
    all_items,
    ensure_loaded,
    lane_module,
    launch_items,
    launch_rows,
    nonzero_items,
    pixel_lanes,
)
from ..sampling import tangent_frame
from ..settings import Settings
from .occlusion.common import (
    Frame,
    OcclusionParams,
    OcclusionResult,
    cached_table,
    derive_params,
    lane_inputs_type,
    lane_views,
    pattern_row,
    sample_rows,
)
from .occlusion.horizon import (
    FSECTORS,
    HALF_PI,
    PI,
    SECTOR_COS,
    SECTOR_SIN,
    HorizonParams,
    cached_horizon_table,
    fast_atan2,
    horizon_params,
    occluder_bits,
    walk_lengths,
    walk_planes,
)
from .raster import GBuffer, pixel_albedo

wp.set_module_options(FMA_OPTIONS)


@wp.func
def pixel_of(p: OcclusionParams, fc: float, fr: float) -> int:
    """Flat index of the pixel holding screen position (fc, fr), clamped as ``occluded_at`` reads it."""
    ic = int(wp.min(wp.where(fc > 0.0, fc, 0.0), p.fwidth - 1.0))
    ir = int(wp.min(wp.where(fr > 0.0, fr, 0.0), p.fheight - 1.0))
    return ir * p.width + ic


@wp.func(inline=True)
def sender_faces(x: wp.vec3, k: int, flat_position: wp.array2d(dtype=float), flat_normal: wp.array2d(dtype=float)) -> bool:
    """Whether the G-buffer pixel k (flat index into (H W, 3) float views) faces x: its Lo reaches x."""
    y = wp.vec3(flat_position[k, 0], flat_position[k, 1], flat_position[k, 2])
    n = wp.vec3(flat_normal[k, 0], flat_normal[k, 1], flat_normal[k, 2])
    return wp.dot(n, x - y) > 0.0


@wp.func
def group_marked(p: OcclusionParams, steps: wp.array3d(dtype=wp.uint32), row: int, c0: int, lanes: int) -> wp.uint32:
    """The union of the marked bits of the `lanes` pixels from column c0 (past the edge: the last pixel)."""
    m = wp.uint32(0)
    for j in range(lanes):
        cl = wp.min(c0 + j, p.width - 1)
        for wd in range(steps.shape[2]):
            m = m | steps[row, cl, wd]
    return m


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
def sector_edge_weight(sectors: wp.array2d(dtype=float), i: int, base: float, cb: float, sb: float, nv: float,
                       nd: float) -> float:
    """G at the start of sector i (angle base + i pi / 32; cb, sb the cosine and sine of base), the
    cosine and sine of i pi / 32 read from `sectors` (``sector_table``)."""
    c = cb * sectors[i, 0] - sb * sectors[i, 1]
    s = sb * sectors[i, 0] + cb * sectors[i, 1]
    return arc_weight(base + float(i) * (PI / FSECTORS), c, s, nv, nd)


def _make_gatherers(lanes: int) -> dict:
    """The gather kernels for `lanes` pixel lanes (``common``'s "pixel lanes"), keyed "points",
    "bitmask" and "horizon". A group of lanes walks the union of its lanes' marked samples or steps in
    order; a lane takes a sample or step only where its own bit is set, so that each lane sums exactly
    what the one-pixel walk sums, in the same order. Each step runs as loops over the lanes of one kind:
    arithmetic in every lane, branch-free (SIMD); G-buffer reads in the lanes that need them only (a
    plain loop: the reads would be gathers, which keep a loop scalar on CPUs whose gathers are slow,
    ``common.lane_inputs_type``). A group without a marked bit (CUDA runs every group) returns at once;
    e is zeroed before the launch."""
    Mask = wp.types.vector(length=lanes, dtype=wp.uint32)
    Ints = wp.types.vector(length=lanes, dtype=wp.int32)
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Inputs = lane_inputs_type(lanes)
    Acc = wp.types.matrix(shape=(3, lanes), dtype=wp.float32)
    Frames = wp.types.matrix(shape=(9, lanes), dtype=wp.float32)  # points: the tangent frame, row-major
    PointRow = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)  # ``point_rows``
    SliceRow = wp.types.matrix(shape=(3, lanes), dtype=wp.float32)  # ``horizon.horizon_rows``
    # slices, per lane: |x| (0), x / |x| (1..3), the view frame's e1 (4..6) and e2 (7..9), t_max (10)
    View = wp.types.matrix(shape=(11, lanes), dtype=wp.float32)
    # per lane and slice: screen map d0, d1, u0, u1, v0, v1 (0..5), n.v, n.d, |n_p| (6..8), the walk
    # lengths t+, t- (9, 10), the sector base angle and its cosine and sine (11..13), the horizon
    # cosines (14, 15)
    Slice = wp.types.matrix(shape=(16, lanes), dtype=wp.float32)

    def gather_points(item0: int, items: wp.array(dtype=wp.int32), ngroups: int, p: OcclusionParams,
                      gb_position: wp.array3d(dtype=float), gb_normal: wp.array3d(dtype=float),
                      flat_position: wp.array2d(dtype=float), flat_normal: wp.array2d(dtype=float),
                      direct: wp.array2d(dtype=float), pattern: wp.array2d(dtype=PointRow), steps: wp.array3d(dtype=wp.uint32),
                      out_e: wp.array3d(dtype=float)):
        i, _one = wp.tid()
        row = items[item0 + i] // ngroups
        group = items[item0 + i] - row * ngroups
        c0 = group * wp.static(lanes)
        acc = Acc()
        if group_marked(p, steps, row, c0, wp.static(lanes)) != wp.uint32(0):  # (CUDA lists every group)
            gx = Inputs()
            j = int(0)
            while j < wp.static(lanes):
                cl = wp.min(c0 + j, p.width - 1)
                for k in range(3):
                    gx[k, j] = gb_position[row, cl, k]
                    gx[3 + k, j] = gb_normal[row, cl, k]
                j += 1
            fr = Frames()
            j = int(0)
            while j < wp.static(lanes):
                f = tangent_frame(wp.vec3(gx[3, j], gx[4, j], gx[5, j]))
                for a in range(3):
                    for b in range(3):
                        fr[a * 3 + b, j] = f[a, b]
                j += 1
            q = pattern_row(p, row, c0)
            for wd in range(steps.shape[2]):
                mask = Mask()
                todo = wp.uint32(0)
                j = int(0)
                while j < wp.static(lanes):
                    m = steps[row, wp.min(c0 + j, p.width - 1), wd]
                    # nothing on background, nor past the image's edge
                    mask[j] = wp.where(gx[2, j] < 0.0 and c0 + j < p.width, m, wp.uint32(0))
                    todo = todo | mask[j]
                    j += 1
                while todo != wp.uint32(0):
                    rest = todo & (todo - wp.uint32(1))
                    low = todo ^ rest
                    todo = rest
                    pt = pattern[q, wd * 32 + int(wp.bit_count(low - wp.uint32(1)))]
                    ks = Ints()
                    j = int(0)
                    while j < wp.static(lanes):  # where the sample lands, in every lane
                        x = wp.vec3(gx[0, j], gx[1, j], gx[2, j])
                        f = wp.mat33(fr[0, j], fr[1, j], fr[2, j], fr[3, j], fr[4, j], fr[5, j], fr[6, j], fr[7, j],
                                     fr[8, j])
                        sp = x + f * wp.vec3(pt[0, j], pt[1, j], pt[2, j]) * p.radius
                        ds = -sp[2]
                        ks[j] = pixel_of(p, p.sx * sp[0] / ds + p.half_width, p.half_height - p.sy * sp[1] / ds)
                        j += 1
                    j = int(0)
                    while j < wp.static(lanes):  # the sender, read by the lanes that marked the sample only
                        if (mask[j] & low) != wp.uint32(0):
                            k = ks[j]
                            if sender_faces(wp.vec3(gx[0, j], gx[1, j], gx[2, j]), k, flat_position, flat_normal):
                                for ch in range(3):
                                    acc[ch, j] = acc[ch, j] + pt[3, j] * direct[k, ch]
                        j += 1
            j = int(0)
            while j < wp.static(lanes):
                if c0 + j < p.width:
                    for ch in range(3):
                        out_e[row, c0 + j, ch] = acc[ch, j]
                j += 1

    def slices_kernel(kind: str):
        def gather_slices(item0: int, items: wp.array(dtype=wp.int32), ngroups: int, p: OcclusionParams,
                          h: HorizonParams, gb_position: wp.array3d(dtype=float), gb_normal: wp.array3d(dtype=float),
                          planes: wp.array2d(dtype=float), sectors: wp.array2d(dtype=float),
                          flat_position: wp.array2d(dtype=float), flat_normal: wp.array2d(dtype=float),
                          direct: wp.array2d(dtype=float),
                          pattern: wp.array2d(dtype=SliceRow), steps: wp.array3d(dtype=wp.uint32),
                          out_e: wp.array3d(dtype=float)):
            i, _one = wp.tid()
            row = items[item0 + i] // ngroups
            group = items[item0 + i] - row * ngroups
            c0 = group * wp.static(lanes)
            acc = Acc()
            if group_marked(p, steps, row, c0, wp.static(lanes)) != wp.uint32(0):  # (CUDA lists every group)
                gx = Inputs()
                j = int(0)
                while j < wp.static(lanes):
                    cl = wp.min(c0 + j, p.width - 1)
                    for k in range(3):
                        gx[k, j] = gb_position[row, cl, k]
                        gx[3 + k, j] = gb_normal[row, cl, k]
                    j += 1
                vw = View()
                j = int(0)
                while j < wp.static(lanes):
                    x = wp.vec3(gx[0, j], gx[1, j], gx[2, j])
                    xn = wp.max(wp.length(x), 1.0e-30)
                    ax = x / xn
                    fv = tangent_frame(-ax)
                    rr = p.radius / xn
                    vw[0, j] = xn
                    for a in range(3):
                        vw[1 + a, j] = ax[a]
                        vw[4 + a, j] = fv[a, 0]
                        vw[7 + a, j] = fv[a, 1]
                    vw[10, j] = wp.where(rr < 1.0, wp.min(rr / wp.sqrt(wp.max(1.0 - rr * rr, 1.0e-12)), h.t_cap), h.t_cap)
                    j += 1
                r2 = p.radius * p.radius
                q = pattern_row(p, row, c0)
                sv = Slice()
                masks = Mask()  # bitmask: the sectors covered so far in the current slice
                cur_sl = int(-1)
                for wd in range(steps.shape[2]):
                    marks = Mask()
                    todo = wp.uint32(0)
                    j = int(0)
                    while j < wp.static(lanes):
                        m = steps[row, wp.min(c0 + j, p.width - 1), wd]
                        marks[j] = wp.where(gx[2, j] < 0.0 and c0 + j < p.width, m, wp.uint32(0))
                        todo = todo | marks[j]
                        j += 1
                    while todo != wp.uint32(0):
                        rest = todo & (todo - wp.uint32(1))
                        low = todo ^ rest
                        todo = rest
                        b = wd * 32 + int(wp.bit_count(low - wp.uint32(1)))
                        sl = b // (2 * h.steps)
                        if sl != cur_sl:  # every lane sets up the slice (``horizon``'s walk)
                            cur_sl = sl
                            pt0 = pattern[q, sl * h.steps]
                            j = int(0)
                            while j < wp.static(lanes):
                                ax = wp.vec3(vw[1, j], vw[2, j], vw[3, j])
                                d = (pt0[0, j] * wp.vec3(vw[4, j], vw[5, j], vw[6, j])
                                     + pt0[1, j] * wp.vec3(vw[7, j], vw[8, j], vw[9, j]))
                                d0 = -ax[2]
                                d1 = -d[2]
                                u0 = p.sx * ax[0] + p.half_width * d0
                                u1 = p.sx * d[0] + p.half_width * d1
                                v0 = p.half_height * d0 - p.sy * ax[1]
                                v1 = p.half_height * d1 - p.sy * d[1]
                                n = wp.vec3(gx[3, j], gx[4, j], gx[5, j])
                                nv = -wp.dot(n, ax)
                                nd = wp.dot(n, d)
                                npl = wp.max(wp.sqrt(nv * nv + nd * nd), 1.0e-30)
                                reach = walk_lengths(p, u0, u1, v0, v1, d0, d1, vw[10, j])
                                sv[0, j] = d0
                                sv[1, j] = d1
                                sv[2, j] = u0
                                sv[3, j] = u1
                                sv[4, j] = v0
                                sv[5, j] = v1
                                sv[6, j] = nv
                                sv[7, j] = nd
                                sv[8, j] = npl
                                sv[9, j] = reach[0]
                                sv[10, j] = reach[1]
                                sv[11, j] = fast_atan2(nd, nv) - HALF_PI
                                sv[12, j] = nd / npl
                                sv[13, j] = -nv / npl
                                sv[14, j] = -nd / npl
                                sv[15, j] = nd / npl
                                masks[j] = wp.uint32(0)
                                j += 1
                        k = (b // 2) % h.steps
                        side = b % 2
                        sgn = float(1 - 2 * side)
                        frac = pattern[q, sl * h.steps + k]
                        w = Lanes()
                        kks = Ints()
                        ts = Lanes()
                        des = Lanes()
                        seen = Mask()  # on screen
                        dcs = Lanes()  # the step's offset from its pixel's centre
                        drs = Lanes()
                        j = int(0)
                        while j < wp.static(lanes):  # where the step lands, in every lane
                            t = sgn * wp.where(side == 0, sv[9, j], sv[10, j]) * frac[2, j]
                            de = sv[0, j] + sv[1, j] * t
                            fc = (sv[2, j] + sv[3, j] * t) / de
                            fr = (sv[4, j] + sv[5, j] * t) / de
                            on_screen = de > 0.0 and fc >= 0.0 and fr >= 0.0 and fc < p.fwidth and fr < p.fheight
                            ic = int(wp.min(wp.where(fc > 0.0, fc, 0.0), p.fwidth - 1.0))
                            ir = int(wp.min(wp.where(fr > 0.0, fr, 0.0), p.fheight - 1.0))
                            kks[j] = ir * p.width + ic
                            ts[j] = t
                            des[j] = de
                            seen[j] = wp.where(on_screen, wp.uint32(1), wp.uint32(0))
                            dcs[j] = fc - float(ic) - 0.5
                            drs[j] = fr - float(ir) - 0.5
                            j += 1
                        inv0s = Lanes()  # the depth plane there, read by the lanes that marked the step only (0: none)
                        igs = Lanes()
                        exs = Lanes()
                        j = int(0)
                        while j < wp.static(lanes):
                            if (marks[j] & low) != wp.uint32(0):
                                kk = kks[j]
                                inv0 = planes[kk, 0]
                                inv0s[j] = inv0
                                igs[j] = inv0 + planes[kk, 1] * dcs[j] + planes[kk, 2] * drs[j]
                                if wp.static(kind == "bitmask"):
                                    exs[j] = planes[kk, 3]
                            j += 1
                        fresh = Mask()
                        pending = wp.uint32(0)
                        j = int(0)
                        while j < wp.static(lanes):
                            mine = (marks[j] & low) != wp.uint32(0)
                            t = ts[j]
                            de = des[j]
                            inv0 = inv0s[j]
                            ig = wp.where(igs[j] > 0.0, igs[j], inv0)
                            ok = seen[j] != wp.uint32(0) and inv0 > 0.0
                            qs = wp.where(ok, ig * de, 1.0)
                            u = 1.0 + p.bias * ig
                            xn = vw[0, j]
                            if wp.static(kind == "bitmask"):
                                bits = wp.where(mine, occluder_bits(ok, u, ig, exs[j], h.thickness, qs, xn, t, r2, sv[11, j]),
                                                wp.uint32(0))
                                fresh[j] = bits & ~masks[j]
                                masks[j] = masks[j] | bits
                                pending = pending | fresh[j]
                            else:
                                nv = sv[6, j]
                                nd = sv[7, j]
                                fa = xn * qs - u
                                fb = t * u
                                rho = wp.sqrt(wp.max(fa * fa + fb * fb, 1.0e-30))
                                ok = ok and rho < p.radius * qs
                                hc = fa / rho
                                lim = wp.where(side == 0, -nd / sv[8, j], nd / sv[8, j])
                                hf = lim + (hc - lim) * wp.clamp((p.radius * qs - rho) * h.inv_falloff / qs, 0.0, 1.0)
                                hc = wp.where(h.inv_falloff > 0.0, hf, hc)
                                cur = wp.where(side == 0, sv[14, j], sv[15, j])
                                raise_ = mine and ok and hc > cur
                                # the arc between the old and the new horizon, on this side's half (th of sign sgn)
                                s_old = sgn * wp.sqrt(wp.max(1.0 - cur * cur, 0.0))
                                s_new = sgn * wp.sqrt(wp.max(1.0 - hc * hc, 0.0))
                                wa = sgn * (arc_weight(fast_atan2(s_old, cur), cur, s_old, nv, nd)
                                            - arc_weight(fast_atan2(s_new, hc), hc, s_new, nv, nd))
                                w[j] = wp.where(raise_, wa, 0.0)
                                sv[14, j] = wp.where(raise_ and side == 0, hc, sv[14, j])
                                sv[15, j] = wp.where(raise_ and side != 0, hc, sv[15, j])
                            j += 1
                        if wp.static(kind == "bitmask"):
                            while pending != wp.uint32(0):  # per run of new sectors [lo, end): G(end) - G(lo)
                                pending = wp.uint32(0)
                                j = int(0)
                                while j < wp.static(lanes):
                                    fb = fresh[j]
                                    low_b = fb & (~fb + wp.uint32(1))
                                    carry = fb + low_b  # the run cleared, the bit just past it set (lost past bit 31)
                                    past = carry & ~fb
                                    lo = int(wp.bit_count(low_b - wp.uint32(1)))
                                    end = wp.where(past != wp.uint32(0), int(wp.bit_count(past - wp.uint32(1))), 32)
                                    g = (sector_edge_weight(sectors, end, sv[11, j], sv[12, j], sv[13, j], sv[6, j], sv[7, j])
                                         - sector_edge_weight(sectors, lo, sv[11, j], sv[12, j], sv[13, j], sv[6, j], sv[7, j]))
                                    w[j] = wp.where(fb != wp.uint32(0), w[j] + g, w[j])
                                    fresh[j] = fb & carry
                                    pending = pending | fresh[j]
                                    j += 1
                        j = int(0)
                        while j < wp.static(lanes):  # the sender, read by the lanes the step gives weight to only
                            if w[j] != 0.0:
                                kk = kks[j]
                                if sender_faces(wp.vec3(gx[0, j], gx[1, j], gx[2, j]), kk, flat_position, flat_normal):
                                    for ch in range(3):
                                        acc[ch, j] = acc[ch, j] + (w[j] * h.inv_slices) * direct[kk, ch]
                            j += 1
                j = int(0)
                while j < wp.static(lanes):
                    if c0 + j < p.width:
                        for ch in range(3):
                            out_e[row, c0 + j, ch] = acc[ch, j]
                    j += 1

        return gather_slices

    module = wp.get_module(lane_module(__name__, lanes, SIMD_OPTIONS))
    out = {"points": wp.Kernel(gather_points, key=f"gather_points_{lanes}", module=module)}
    for kind in ("bitmask", "horizon"):
        out[kind] = wp.Kernel(slices_kernel(kind), key=f"gather_{kind}_{lanes}", module=module)
    return out


@wp.kernel
def mark_groups(row0: int, steps: wp.array2d(dtype=wp.uint32), width: int, lanes: int,
                out_groups: wp.array2d(dtype=wp.int32)):
    """1 where any pixel of the group of `lanes` pixels from column group * lanes has a marked bit;
    `steps` (H, W words): ``OcclusionResult.steps`` with each row's words in one run."""
    r, group = wp.tid()
    row = row0 + r
    words = steps.shape[1] // width
    m = wp.uint32(0)
    for i in range(group * lanes * words, wp.min(group * lanes + lanes, width) * words):
        m = m | steps[row, i]
    out_groups[row, group] = wp.where(m != wp.uint32(0), 1, 0)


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


def point_rows(pattern: np.ndarray) -> np.ndarray:
    """(4, sets, N): each sample's tangent-frame offset in units of R and its normalised cosine weight c_i."""
    rows = sample_rows(pattern)
    return np.stack([rows["ox"], rows["oy"], rows["oz"], rows["c"]])


@functools.cache
def sector_table(device: str) -> wp.array:
    """(33, 2) the cosine and sine of i pi / 32, ``horizon.SECTOR_COS`` and ``SECTOR_SIN``, as an array:
    the constant vectors indexed by a variable cost more (Warp makes them function-local constants;
    bitmask gather 0.81x -> 0.61x the one-pixel kernel's time, figure1 640x360, one thread)."""
    return wp.array(np.stack([np.array(SECTOR_COS), np.array(SECTOR_SIN)], -1).astype(np.float32), dtype=float,
                    device=device)


@functools.cache
def gatherers(lanes: int) -> dict:
    """The gather kernels for `lanes` pixel lanes (``_make_gatherers``), made on first use, all three at
    once so that their module compiles once."""
    return _make_gatherers(lanes)


def gather(gbuffer: GBuffer, frame: Frame, settings: Settings, direct: wp.array, sampled: OcclusionResult) -> wp.array:
    """(H, W) vec3 e = (1/pi) int over occluded directions of Lo cos, Lo read from `direct` (the frame's
    direct exit radiance), before the blur and the receiver's albedo. `sampled`: the direct pass's
    result with these settings and ``Frame.record_steps`` (its ``steps``). A new array; inputs untouched."""
    return gather_groups(gbuffer, frame, settings, direct, sampled)[0]


def gather_groups(gbuffer: GBuffer, frame: Frame, settings: Settings, direct: wp.array,
                  sampled: OcclusionResult) -> tuple[wp.array, wp.array]:
    """``gather``'s e, and (H, ceil(W / lanes)) int32 per lane group of this device's lane count: 0
    where none of its pixels has a marked sample or step (e is 0 there), else 1
    (``filtering.deinterleave_indirect``'s `groups`)."""
    if sampled.steps is None:
        raise ValueError("the bounce needs the direct pass's recorded steps (Frame.record_steps)")
    device = gbuffer.device
    ensure_loaded(__name__, device)
    lanes = pixel_lanes(device)
    params = derive_params(settings, frame, lanes)
    shape = gbuffer.shape
    groups = buffers.empty((shape[0], -(-shape[1] // lanes)), wp.int32, device)
    steps = sampled.steps
    launch_rows(mark_groups, groups.shape, [steps.reshape((shape[0], shape[1] * steps.shape[2])), shape[1], lanes, groups],
                device)
    # the gather's threads: on CPU the marked groups only (the others are 0: the memset), on CUDA all
    items = nonzero_items(groups) if wp.get_device(device).is_cpu else all_items(groups.shape, device)
    out = buffers.empty(shape, wp.vec3, device)
    out.zero_()
    n = shape[0] * shape[1]
    flat = [gbuffer.position.reshape(n).view(float), gbuffer.sh_normal.reshape(n).view(float),
            direct.reshape(n).view(float)]
    visibility = visibility_of(settings)
    if visibility == "points":
        inputs = [params, *lane_views(gbuffer), *flat, cached_table(("gather",), settings, lanes, device, point_rows)]
    else:
        inputs = [params, horizon_params(settings, frame, params), *lane_views(gbuffer),
                  walk_planes(gbuffer, settings), sector_table(str(device)), *flat,
                  cached_horizon_table(settings, lanes, device)]
    launch_items(gatherers(lanes)[visibility], items, [groups.shape[1], *inputs, sampled.steps, out.view(float)],
                 device, lanes)
    return out, groups


def add_indirect(e: wp.array, gbuffer: GBuffer, direct: wp.array) -> tuple[wp.array, wp.array]:
    """(indirect, rgb): the receiver's albedo times the (filtered) gather, and direct + indirect."""
    device = e.device
    ensure_loaded(__name__, device)
    indirect = buffers.empty(gbuffer.shape, wp.vec3, device)
    rgb = buffers.empty(gbuffer.shape, wp.vec3, device)
    launch_rows(shade_indirect, gbuffer.shape, [e, gbuffer.prim_index, gbuffer.face_albedo, direct, indirect, rgb], device)
    return indirect, rgb

