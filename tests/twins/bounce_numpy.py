"""A numpy twin of the screen-space bounce's gather (``render.indirect.gather``), pixel by pixel in
float64: it walks every sample or slice step itself (no recorded bits), tests occlusion on the
G-buffer's depth planes, and gives each occluded sample, each horizon raise and each newly covered
run of sectors its sender's direct radiance with the cosine weight defined in docs/method.md. Slow
(Python loops): for tiny images only."""
from __future__ import annotations

import math

import numpy as np

from warp_sshao.render.occlusion.common import DEPTH_BIAS, sample_rows, seeded_pattern
from warp_sshao.render.occlusion.horizon import horizon_rows
from warp_sshao.sampling import tangent_frame_np
from warp_sshao.settings import thickness_world


def _screen(camera):
    tan_y = math.tan(math.radians(camera.fov_y_deg) / 2)
    tan_x = tan_y * camera.width / camera.height
    return camera.width / (2 * tan_x), camera.height / (2 * tan_y), tan_x, tan_y


def _lookup(planes, width, height, fc, fr):
    ic = int(min(max(fc, 0.0), width - 1.0))
    ir = int(min(max(fr, 0.0), height - 1.0))
    k = ir * width + ic
    inv0 = planes[k, 0]
    inv = inv0 + planes[k, 1] * (fc - ic - 0.5) + planes[k, 2] * (fr - ir - 0.5)
    return (inv if inv > 0 else inv0), inv0, k


def _sender(x, k, pos, nrm, direct):
    return direct[k] if np.dot(nrm[k], x - pos[k]) > 0 else np.zeros(3)


def _g(th, nv, nd):
    """int_0^th (nv cos t + nd sin t) |sin t| dt, held at +-pi beyond."""
    t = min(max(th, -math.pi), math.pi)
    s, c = math.sin(t), math.cos(t)
    return math.copysign(1.0, t) * (0.5 * nv * s * s + nd * (0.5 * t - 0.5 * s * c))


def gather_points_np(gb: dict, planes, direct, camera, radius: float, settings) -> np.ndarray:
    """e (H, W, 3) of the point samples (ssdo, sshao --visibility points)."""
    h, w = gb["position"].shape[:2]
    sx, sy, _, _ = _screen(camera)
    rows = sample_rows(seeded_pattern(settings))
    pos = gb["position"].reshape(-1, 3).astype(np.float64)
    nrm = gb["sh_normal"].reshape(-1, 3).astype(np.float64)
    dl = direct.reshape(-1, 3).astype(np.float64)
    bias = DEPTH_BIAS * radius
    e = np.zeros((h, w, 3))
    for row in range(h):
        for col in range(w):
            x = pos[row * w + col]
            if x[2] >= 0:
                continue
            f = tangent_frame_np(nrm[row * w + col])
            s = (row % 4) * 4 + col % 4 if settings.interleave else 0
            near = -x[2] - radius if settings.range_check else -1.0
            for i in range(settings.samples):
                o = np.array([rows["ox"][s, i], rows["oy"][s, i], rows["oz"][s, i]])
                p = x + radius * (f @ o)
                ds = -p[2]
                fc, fr = sx * p[0] / ds + w / 2, h / 2 - sy * p[1] / ds
                if not (ds > 0 and 0 <= fc < w and 0 <= fr < h):
                    continue
                inv, inv0, k = _lookup(planes, w, h, fc, fr)
                if inv0 > 0 and inv * (ds - bias) > 1 and inv * near <= 1:
                    e[row, col] += rows["c"][s, i] * _sender(x, k, pos, nrm, dl)
    return e


def gather_slices_np(gb: dict, planes, direct, camera, radius: float, settings, bitmask: bool, exits=None) -> np.ndarray:
    """e (H, W, 3) of the slice walk (sshao --visibility horizon / bitmask, vbao), hard cut at R. `exits`:
    the G-buffer's exit layer (depths, 0 = none), which the bitmask's back end reaches to with
    ``settings.exit_layer``."""
    h, w = gb["position"].shape[:2]
    sx, sy, tan_x, tan_y = _screen(camera)
    t_cap = math.tan(min(2 * math.atan(math.hypot(tan_x, tan_y)), math.radians(89.0)))
    thick = thickness_world(settings, radius)
    steps, slices = settings.steps, settings.slices
    pat = horizon_rows(settings)  # (3, 16, S K): cos phi, sin phi, step fraction
    pos = gb["position"].reshape(-1, 3).astype(np.float64)
    nrm = gb["sh_normal"].reshape(-1, 3).astype(np.float64)
    dl = direct.reshape(-1, 3).astype(np.float64)
    bias = DEPTH_BIAS * radius
    sector = math.pi / 32
    e = np.zeros((h, w, 3))
    for row in range(h):
        for col in range(w):
            x = pos[row * w + col]
            if x[2] >= 0:
                continue
            n = nrm[row * w + col]
            xn = np.linalg.norm(x)
            a = x / xn
            fv = tangent_frame_np(-a)
            rr = radius / xn
            tmax = min(rr / math.sqrt(max(1 - rr * rr, 1e-12)), t_cap) if rr < 1 else t_cap
            s = (row % 4) * 4 + col % 4 if settings.interleave else 0
            for sl in range(slices):
                d = pat[0, s, sl * steps] * fv[:, 0] + pat[1, s, sl * steps] * fv[:, 1]
                d0, d1 = -a[2], -d[2]
                u0, u1 = sx * a[0] + w / 2 * d0, sx * d[0] + w / 2 * d1
                v0, v1 = h / 2 * d0 - sy * a[1], h / 2 * d1 - sy * d[1]
                nv, nd = -np.dot(n, a), np.dot(n, d)
                npl = max(math.hypot(nv, nd), 1e-30)
                lengths = [tmax, tmax]  # each side to R or to where its screen line leaves the image
                for num, den in ((-u0, u1), (w * d0 - u0, u1 - w * d1), (-v0, v1), (h * d0 - v0, v1 - h * d1), (-d0, d1)):
                    tb = num / (den if den != 0 else 1e-30)
                    side = 0 if tb > 0 else 1
                    if tb != 0:
                        lengths[side] = min(lengths[side], abs(tb))
                base = math.atan2(nd, nv) - math.pi / 2
                mask = 0
                hor = [-nd / npl, nd / npl]
                for k in range(steps):
                    for side in range(2):
                        sgn = 1 - 2 * side
                        t = sgn * lengths[side] * pat[2, s, sl * steps + k]
                        de = d0 + d1 * t
                        fc, fr = (u0 + u1 * t) / de, (v0 + v1 * t) / de
                        if not (de > 0 and 0 <= fc < w and 0 <= fr < h):
                            continue
                        ig, inv0, kk = _lookup(planes, w, h, fc, fr)
                        if inv0 <= 0:
                            continue
                        # the step's point p = lambda e (e = a + t d), pushed back by the bias
                        lam = (1 / ig + bias) / de
                        wgt = 0.0
                        if bitmask:
                            lam_b = (1 / ig + bias + thick) / de
                            if settings.exit_layer and exits is not None and exits[kk] > 0:
                                lam_b = max(lam_b, (exits[kk] + bias) / de)
                            # the segment [lam, lam_b] of the ray, cut to |p - x| < R
                            w2 = 1 + t * t
                            disc = radius ** 2 * w2 - t * t * xn * xn
                            if disc <= 0:
                                continue
                            lo = max(lam, (xn - math.sqrt(disc)) / w2)
                            hi = min(lam_b, (xn + math.sqrt(disc)) / w2)
                            if lo >= hi:
                                continue
                            ths = [math.atan2(lm * t, xn - lm) for lm in (lo, hi)]
                            a0, a1 = (min(ths) - base) / sector, (max(ths) - base) / sector
                            first = math.ceil(min(max(a0, 0), 32) - 0.5)
                            last = math.floor(min(max(a1, 0), 32) - 0.5)
                            if last < first or last < 0 or first > 31:
                                continue
                            bits = sum(1 << i for i in range(max(first, 0), min(last, 31) + 1))
                            fresh = bits & ~mask
                            mask |= bits
                            for i in range(32):
                                if fresh >> i & 1:
                                    wgt += _g(base + (i + 1) * sector, nv, nd) - _g(base + i * sector, nv, nd)
                        else:
                            fa, fb = xn - lam, lam * t
                            rho = math.hypot(fa, fb)
                            if rho >= radius:
                                continue
                            hc = fa / rho
                            if hc > hor[side]:
                                th_old = sgn * math.acos(min(max(hor[side], -1), 1))
                                th_new = sgn * math.acos(min(max(hc, -1), 1))
                                wgt = sgn * (_g(th_old, nv, nd) - _g(th_new, nv, nd))
                                hor[side] = hc
                        if wgt:
                            e[row, col] += wgt / slices * _sender(x, kk, pos, nrm, dl)
    return e
