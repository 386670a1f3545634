"""Horizon and visibility-bitmask occlusion on the G-buffer: GTAO (Jimenez et al. 2016, "Practical
Real-Time Strategies for Accurate Indirect Occlusion"), the visibility bitmask (Therrien, Levesque and
Gilet 2023, "Screen Space Indirect Lighting with Visibility Bitmask") and both projected into SH for
SSSHO. One slice walk serves all of them.

Slices. Directions about the view vector v = -x/|x| of the shaded point x are written in polar
coordinates about v: w = cos(th) v + sin(th) d(phi), d(phi) = cos(phi) e1 + sin(phi) e2 (e1, e2, v the
frame ``tangent_frame(v)``), th in (-pi, pi], phi in [0, pi), dw = |sin th| dth dphi. So any integral
over the sphere is pi times the mean over phi of a slice integral, and S slices at phi_0 + j pi / S
(phi_0 from the 4x4 interleave) estimate it. Slicing uniformly about v (not in screen angle) keeps this
exact for off-axis pixels.

The walk. The slice plane contains the eye, so it projects to a screen line through the pixel; the
camera ray e(t) = a + t d (a = x/|x|, t = tan of its angle to a) lands at column (U0 + U1 t) / (D0 + D1 t)
and row (V0 + V1 t) / (D0 + D1 t) at depth D0 + D1 t per unit of e (a screen map like
``common.lane_column``'s). K steps per side, t = +-t_max f_k with f_k = (k + jitter) / K, uniform (XeGTAO
packs them towards the pixel with a power 2; with the hard cut at R the horizon is set near R, and the
uniform steps measured better: docs/horizon.md). t_max is the tangent of the ray angle of the circle of
radius R about x (asin(R/|x|)), or less where the side's screen line leaves the image first. Each step
reads the G-buffer's inverse depth at its exact sub-pixel position from the pixel's depth plane
(``GBuffer.plane``), so the point p = lambda e it reconstructs lies in the slice plane exactly (the
shortcut of snapping to pixel centres moves it off the plane and reads occlusion on an open plane).
p - x = (lambda - |x|) a + lambda t d: its angle th from v is atan2(lambda t, |x| - lambda). Occluders
are pushed back in depth by the depth bias (``common.DEPTH_BIAS`` R), as the point test wants a
sample that much behind the surface; only points within R of x count (hard cut; ``falloff``
blends the horizon of points in the outer part of R to the tangent plane, XeGTAO's falloff).

Visibility per slice, inside the normal's half circle [g - pi/2, g + pi/2] (g the angle of the normal
projected into the slice):
  horizon: per side, the sample direction closest to v; everything beyond it is occluded (GTAO). In
    gtao a sample on an occluder the exit layer shows thinner than the thickness gets XeGTAO's
    thin-occluder compensation (``thin_stretch``): the heightfield puts solid matter behind every
    occluder, which for a 2 cm board is wrong by most of R.
  bitmask: 32 sectors of pi/32 spanning the half circle; a sample stands for the segment from its
    point to that point pushed back in depth by the thickness, and occludes the sectors whose centres
    lie between the angles of the segment's part inside the ball of radius R about x (the hard cut of
    a solid: a segment whose front lies beyond R can still reach into the ball. Against dropping the
    whole sample when its front is beyond R, 1 x 8, AO PSNR: spheres 24.90 -> 25.75, thin 28.07 ->
    27.43, terrain 36.17 -> 36.52, five-scene mean 31.42 -> 31.45 dB; held out: figure1 24.02 ->
    24.94, bunny 30.01 -> 30.85 dB).

Estimators. Occluded arcs [lo, hi] enter through the antiderivatives J_ab(th) = int_0^th c^a s^b |s|
(c = cos, s = sin), a + b <= D, exact (a Fourier series of degree D + 1, ``j_table``): per slice the
arcs' 2D moments Q_ab, then the slice frame rotates them into moments of w in (e1, e2, v),
M_pqr += cos^p(phi) sin^q(phi) Q_{r, p+q}. Per pixel, "open minus occluded" (``common``):
    ao   = 1 - (1/S) sum_i nF_i M_{e_i}                      (nF the normal in (e1, e2, v))
    shT  = C(n) - (1/S) SH[moments of w (n.w)]               shV = H(n) - (pi/S) SH[M]
SH[.] is ``rotated_monomials`` + ``sh_from_monomials`` of the moments, bands 1..4: exactly the shV and
shT the point estimator defines, so filters, low-pass and shading are unchanged. An open pixel (no
occluded arc) gets ao = 1 and the exact clamped-cosine and hemisphere projections in every band.

GTAO and VBAO are the one-band kernels (ao), with shV to band 1 (the bent normal) when asked.
"""

import functools
import math
import time

import numpy as np
import warp as wp

from ...runtime import buffers
from ...runtime.parallel import interleaved_options, lane_module, launch_rows, pixel_lanes
from ...sampling import PATTERN_SETS, tangent_frame
from ...settings import Settings, estimator_of, thickness_world
from ...sh import clamped_cosine_zonal, hemisphere_zonal, rotated_monomials, sh_from_monomials, sh_zonal_rotate, vec16
from ..raster import GBuffer, plane_rows
from .common import (
    Frame,
    LightMatrix,
    OcclusionParams,
    OcclusionResult,
    derive_params,
    fused_light_matrix,
    light_matrix,
    pattern_row,
    pattern_table,
    zonal_vec4,
)

SECTORS = 32
HALF_PI = wp.constant(0.5 * math.pi)
PI = wp.constant(math.pi)
SECTOR_ANGLE = wp.constant(math.pi / SECTORS)
# float32 all-ones, and the sector count, for the bit masks
ONES = wp.constant(wp.uint32(0xFFFFFFFF))
FSECTORS = wp.constant(float(SECTORS))
_Sectors1 = wp.types.vector(length=SECTORS + 1, dtype=wp.float32)
SECTOR_COS = wp.constant(_Sectors1(*np.cos(np.arange(SECTORS + 1) * math.pi / SECTORS)))
SECTOR_SIN = wp.constant(_Sectors1(*np.sin(np.arange(SECTORS + 1) * math.pi / SECTORS)))

# rows of the horizon pattern table: per (slice j, step k) entry j * K + k, the slice direction and the
# step's fraction of t_max
CPHI, SPHI, FRAC = 0, 1, 2

SLOTS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (2, 0, 0), (1, 1, 0), (1, 0, 1), (0, 2, 0), (0, 1, 1),
         (3, 0, 0), (2, 1, 0), (1, 2, 0), (0, 3, 0), (2, 0, 1), (1, 1, 1), (0, 2, 1)]
"""Exponents (x, y, z) of ``sh.tangent_moments_np``'s 16 moments, the order ``rotated_monomials`` reads."""


@wp.struct
class HorizonParams:
    slices: int
    steps: int
    t_cap: float  # the widest ray angle a walk goes to (tan), the screen's diagonal
    thickness: float  # world units (the bitmask's, gtao's thin-occluder bound)
    inv_falloff: float  # 1 / (falloff R), the falloff's slope (kernels built with the falloff)
    inv_slices: float


def horizon_params(settings: Settings, frame: Frame, p: OcclusionParams) -> HorizonParams:
    h = HorizonParams()
    h.slices, h.steps = settings.slices, settings.steps
    h.t_cap = math.tan(min(2.0 * math.atan(math.hypot(p.tan_x, p.tan_y)), math.radians(89.0)))
    h.thickness = thickness_world(settings, p.radius)
    h.inv_falloff = 1.0 / (settings.falloff * p.radius) if settings.falloff > 0.0 else 0.0
    h.inv_slices = 1.0 / settings.slices
    return h


def horizon_rows(settings: Settings) -> np.ndarray:
    """(3, 16, S K) pattern rows: per set s of the 4x4 interleave, slice j's direction phi = (j + u_s) pi / S
    with u_s = (perm_s + jitter) / 16 (the 16 sets together stratify phi over 16 S slices), and step k's
    fraction f_k = (k + v_s) / K with v_s a second stratified jitter in (0, 1]."""
    s_count, k_count = settings.slices, settings.steps
    rng = np.random.default_rng(settings.seed)
    u = (np.argsort(rng.random(PATTERN_SETS)) + rng.random(PATTERN_SETS)) / PATTERN_SETS
    v = (np.argsort(rng.random(PATTERN_SETS)) + 1.0 - rng.random(PATTERN_SETS)) / PATTERN_SETS
    phi = (np.arange(s_count)[None, :] + u[:, None]) * (math.pi / s_count)  # (16, S)
    frac = (np.arange(k_count)[None, :] + v[:, None]) / k_count  # (16, K)
    rows = np.empty((3, PATTERN_SETS, s_count, k_count))
    rows[CPHI] = np.cos(phi)[:, :, None]
    rows[SPHI] = np.sin(phi)[:, :, None]
    rows[FRAC] = frac[:, None, :]
    return rows.reshape(3, PATTERN_SETS, s_count * k_count)


_TABLES: dict = {}


def cached_horizon_table(settings: Settings, lanes: int, device) -> wp.array:
    key = (settings.slices, settings.steps, settings.seed, bool(settings.interleave), lanes, str(wp.get_device(device)))
    if key not in _TABLES:
        rows = horizon_rows(settings)
        _TABLES[key] = pattern_table(rows if settings.interleave else rows[:, :1], settings.interleave, lanes, device)
    return _TABLES[key]


# ----------------------------------------------------------------------------------------------
# J_ab: antiderivatives of c^a s^b |s| from 0, as Fourier series
# ----------------------------------------------------------------------------------------------
def q_exponents(degree: int) -> list[tuple[int, int]]:
    """(a, b) of the slice moments Q_ab = int c^a s^b |s| dth, a + b <= degree."""
    return [(a, k - a) for k in range(degree + 1) for a in range(k, -1, -1)]


def m_exponents(degree: int) -> list[tuple[int, int, int]]:
    """(p, q, r) of the moments of w in the frame (e1, e2, v), p + q + r <= degree."""
    return [(p, q, k - p - q) for k in range(degree + 1) for p in range(k, -1, -1) for q in range(k - p, -1, -1)]


def j_table(degree: int) -> np.ndarray:
    """(len(q_exponents), 2 K + 1) with K = degree + 1: row (a, b) holds (alpha0, A_1..A_K, B_1..B_K) with
    int_0^th c^a s^(b+1) dt = alpha0 th + sum_k A_k sin(k th) + B_k (cos(k th) - 1); then
    J_ab(th) = sign(th) times that (|s| = sign(th) s on (-pi, pi)). Exact: the integrand is a
    trigonometric polynomial of degree a + b + 1 <= K, its coefficients are the FFT's to rounding."""
    kmax = degree + 1
    n = 64
    t = 2.0 * np.pi * np.arange(n) / n
    out = []
    for a, b in q_exponents(degree):
        f = np.cos(t) ** a * np.sin(t) ** (b + 1)
        al = [np.mean(f)] + [2.0 * np.mean(f * np.cos(k * t)) for k in range(1, kmax + 1)]
        be = [2.0 * np.mean(f * np.sin(k * t)) for k in range(1, kmax + 1)]
        row = [al[0]] + [al[k] / k for k in range(1, kmax + 1)] + [-be[k - 1] / k for k in range(1, kmax + 1)]
        out.append(row)
    tab = np.array(out)
    tab[np.abs(tab) < 1e-12] = 0.0
    return tab


def j_np(degree: int, th) -> np.ndarray:
    """numpy J_ab(th) for every (a, b) of ``q_exponents`` (tests and the reference)."""
    th = np.asarray(th, np.float64)
    tab = j_table(degree)
    kmax = degree + 1
    k = np.arange(1, kmax + 1)
    sk = np.sin(np.multiply.outer(th, k))
    ck = np.cos(np.multiply.outer(th, k)) - 1.0
    val = tab[:, 0] * th[..., None] + sk @ tab[:, 1:kmax + 1].T + ck @ tab[:, kmax + 1:].T
    return np.sign(th)[..., None] * val


@wp.func(inline=True)
def fast_atan2(y: float, x: float) -> float:
    """atan2 by a degree-11 odd minimax polynomial on [0, 1] and octant reduction: |error| < 2e-6 rad.
    Arithmetic only, so that the pixel-lane loops stay in SIMD registers (a libm call would not)."""
    ax = wp.abs(x)
    ay = wp.abs(y)
    a = wp.min(ax, ay) / wp.max(wp.max(ax, ay), 1.0e-30)
    s = a * a
    r = (((((-0.0117212 * s + 0.05265332) * s - 0.11643287) * s + 0.19354346) * s - 0.33262347) * s
         + 0.99997726) * a
    r = wp.where(ay > ax, HALF_PI - r, r)
    r = wp.where(x < 0.0, PI - r, r)
    return wp.where(y < 0.0, -r, r)


@wp.func(inline=True)
def walk_lengths(p: OcclusionParams, u0: float, u1: float, v0: float, v1: float, d0: float, d1: float,
                 t_max: float) -> wp.vec2:
    """How far (in t) each side of a slice walks, the ray e(t) = a + t d mapped to depth D0 + D1 t,
    column (U0 + U1 t) / depth and row (V0 + V1 t) / depth: t_max, or less where the screen line
    leaves the image or the ray the front of the camera (no step is spent off screen). Shared by the
    walk and the bounce's replay."""
    tp = t_max
    tm = t_max
    for e in range(5):
        # t at which column (e 0, 1), row (2, 3) reaches a border, or the depth 0 (4)
        num = float(0.0)
        den = float(1.0)
        if e < 2:
            num = float(e) * p.fwidth * d0 - u0
            den = u1 - float(e) * p.fwidth * d1
        elif e < 4:
            num = float(e - 2) * p.fheight * d0 - v0
            den = v1 - float(e - 2) * p.fheight * d1
        else:
            num = -d0
            den = d1
        tb = num / wp.where(den != 0.0, den, 1.0e-30)
        tp = wp.where(tb > 0.0, wp.min(tp, tb), tp)
        tm = wp.where(tb < 0.0, wp.min(tm, -tb), tm)
    return wp.vec2(tp, tm)


# XeGTAO's thin-occluder compensation c: the sample offset's component along the view vector is
# stretched by 1 + c before the test against R. For the samples on thin occluders only (the exit
# layer's): AO PSNR gtao, 320x240, R = 0.5, thickness 0.3R, c = 0 / 0.5 / 1.0: thin 24.42 / 27.62 /
# 28.10, spheres 26.99 / 26.79 / 26.91, stairs 31.82 / 32.31 / 32.00 dB (corner, terrain within
# 0.01); held out figure1 23.33 / 24.00 / 23.65, bunny 31.63 / 31.32 / 31.28. On every sample (no
# exit layer) no c keeps both spheres and thin at 26 dB (docs/horizon.md). Not in sshao horizon:
# at its default 2 x 4, c = 0.5 measured thin +1.31 but spheres -0.24, figure1 -0.62, bunny -0.44 dB.
THIN_COMPENSATION = 0.5


@wp.func(inline=True)
def thin_stretch(ig: float, ze: float, thickness: float) -> float:
    """1 + THIN_COMPENSATION where the sample's occluder is thin: its pixel ray leaves the closed
    surface (exit depth ze > 0) less than `thickness` behind the visible point (depth 1/ig); else 1."""
    return wp.where(ze > 0.0 and ig * ze - 1.0 < thickness * ig, 1.0 + THIN_COMPENSATION, 1.0)


@wp.func(inline=True)
def occluder_bits(ok: bool, u: float, ig: float, ze: float, thickness: float, qs: float, xn: float, t: float,
                  r2: float, base: float) -> wp.uint32:
    """The bitmask sectors one step's occluder covers (0: none), shared by the walk and the bounce's replay.
    The occluder is the segment from the step's point to its back end along the pixel ray, lambda q in
    [u, ub]: where the exit layer has the ray leave its closed surface (depth ze > 0: lambda q =
    (ze + bias) ig) or the thickness behind the front, whichever is farther. Only its part inside the
    ball of radius R about x occludes (the hard cut): lambda (1 + t^2) in xn -+ sqrt(disc), all taken times
    (1 + t^2) (the angles are scale-free): no division. Sectors whose centres (i + 1/2) lie between the
    two ends' angles are set. Branch-free, as the lane loop it runs in."""
    ub = u + thickness * ig
    ub = wp.where(ze > 0.0, wp.max(u + ig * ze - 1.0, ub), ub)
    w2 = 1.0 + t * t
    disc = r2 * w2 - t * t * xn * xn
    sq = wp.sqrt(wp.max(disc, 0.0))
    lf = wp.max(u * w2, qs * (xn - sq))
    lb = wp.min(ub * w2, qs * (xn + sq))
    xq = xn * qs * w2
    th_f = fast_atan2(t * lf, xq - lf)
    th_b = fast_atan2(t * lb, xq - lb)
    u0 = (wp.min(th_f, th_b) - base) * (FSECTORS / PI)
    u1 = (wp.max(th_f, th_b) - base) * (FSECTORS / PI)
    first = int(wp.ceil(wp.clamp(u0, 0.0, FSECTORS) - 0.5))
    last = int(wp.floor(wp.clamp(u1, 0.0, FSECTORS) - 0.5))
    b_lo = wp.uint32(wp.clamp(first, 0, 31))
    b_hi = wp.uint32(wp.clamp(last, 0, 31))
    bits = (ONES >> (wp.uint32(31) - b_hi)) & (ONES << b_lo)
    valid = ok and disc > 0.0 and lf < lb and last >= first  # first <= 32, last >= -1: both in 0..31
    return wp.where(valid, bits, wp.uint32(0))



def _make_sampler(lanes: int, bitmask: bool, bands: int, bands_v: int, fused: bool, ao_only: bool, falloff: bool,
                  record: bool = False):
    """The slice-walk kernel for `lanes` pixel lanes: horizon or bitmask visibility, shT (and ao) to
    `bands`, shV to `bands_v` (0: none), or, fused, the shaded (irradiance, ao) (``sshao``'s modes).
    `ao_only`: GTAO and VBAO, bands 1 without shT, with bands_v 0 or 2 (the bent normal). `falloff`:
    the horizon's falloff (a division per step, so the hard cut's kernels go without). `record`: also
    write the step bits (``OcclusionResult.steps``) for the one bounce."""
    nb = bands * bands
    nbv = bands_v * bands_v
    degree = max(bands, bands_v - 1)
    qexp = q_exponents(degree)
    mexp = m_exponents(degree)
    midx = {e: i for i, e in enumerate(mexp)}
    nq, nm = len(qexp), len(mexp)
    kmax = degree + 1
    jt = j_table(degree)
    # J's Fourier coefficients, one row per Q entry: (alpha0, A_1..A_K, B_1..B_K)
    JTab = wp.types.matrix(shape=(nq, 2 * kmax + 1), dtype=wp.float32)
    jtab = wp.constant(JTab(*jt.astype(np.float32).ravel()))
    # M_pqr += cos^p(phi) sin^q(phi) Q_{r, p+q}: per M entry its Q entry and its power of (cos, sin)
    qidx = {e: i for i, e in enumerate(qexp)}
    pows = sorted({(p, q) for p, q, _ in mexp})
    IntM = wp.types.vector(length=nm, dtype=wp.int32)
    m_q = wp.constant(IntM(*[qidx[(r, p + q)] for p, q, r in mexp]))
    m_pw = wp.constant(IntM(*[pows.index((p, q)) for p, q, _ in mexp]))
    IntP = wp.types.vector(length=len(pows), dtype=wp.int32)
    pw_c = wp.constant(IntP(*[p for p, _ in pows]))
    pw_s = wp.constant(IntP(*[q for _, q in pows]))
    Pows = wp.types.vector(length=len(pows), dtype=wp.float32)
    Deg = wp.types.vector(length=degree + 1, dtype=wp.float32)
    # shT slot a: sum_i nF_i M_{a + e_i}; shV slot a: M_a
    IntT = wp.types.matrix(shape=(nb, 3), dtype=wp.int32)
    t_m = wp.constant(IntT(*[midx[(x + (i == 0), y + (i == 1), z + (i == 2))] for (x, y, z) in SLOTS[:nb]
                             for i in range(3)]))
    IntV = wp.types.vector(length=max(nbv, 1), dtype=wp.int32)
    v_m = wp.constant(IntV(*([midx[s] for s in SLOTS[:nbv]] or [0])))

    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Mask = wp.types.vector(length=lanes, dtype=wp.uint32)
    Pattern = wp.types.matrix(shape=(3, lanes), dtype=wp.float32)
    # per lane: x (0..2), |x| (3), frame columns e1 (4..6), e2 (7..9), v (10..12), normal (13..15),
    # t_max (16), R^2 (17)
    State = wp.types.matrix(shape=(18, lanes), dtype=wp.float32)
    # per lane and slice: screen map U0, U1, V0, V1, D0, D1 (0..5), n.v, n.d, |n_p| (6..8),
    # horizon cosines or sector base angle (9, 10), cos/sin phi (11, 12), the horizons' limits (13, 14),
    # each side's walk length in t (15, 16)
    Slice = wp.types.matrix(shape=(17, lanes), dtype=wp.float32)
    QAcc = wp.types.matrix(shape=(nq, lanes), dtype=wp.float32)
    MAcc = wp.types.matrix(shape=(nm, lanes), dtype=wp.float32)
    Lit = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)
    ShT = wp.types.matrix(shape=(nb, lanes), dtype=wp.float32)
    ShV = wp.types.matrix(shape=(max(nbv, 1), lanes), dtype=wp.float32)
    open_t = wp.constant(zonal_vec4(clamped_cosine_zonal(bands)))
    open_v = wp.constant(zonal_vec4(hemisphere_zonal(max(bands_v, 1))))

    def sample_slices(row0: int, p: OcclusionParams, h: HorizonParams, gb_position: wp.array2d(dtype=wp.vec3),
                      gb_normal: wp.array2d(dtype=wp.vec3), planes: wp.array2d(dtype=float),
                      pattern: wp.array2d(dtype=Pattern),
                      light: wp.array(dtype=LightMatrix),
                      light_open: wp.array(dtype=LightMatrix), out_ao: wp.array2d(dtype=float),
                      out_shv: wp.array2d(dtype=vec16), out_sht: wp.array2d(dtype=vec16),
                      out_lit: wp.array2d(dtype=wp.vec4), out_steps: wp.array3d(dtype=wp.uint32)):
        if wp.static(lanes > 1):
            # CPU: down the columns of lane groups (``launch_rows(column_major=True)``), the walks of a
            # group and of the one below share cache lines (1280x720, 2 threads, AVX2: bitmask -2 to -4%)
            group, r = wp.tid()
        else:  # CUDA: neighbouring threads along a row, whose reads coalesce
            r, group = wp.tid()
        row = row0 + r
        c0 = group * wp.static(lanes)
        st = State()
        # the G-buffer reads in a loop of their own (their clamped column keeps a loop scalar), so that
        # the frame setup below runs in SIMD lanes (bitmask kernel 640x360, one thread, AVX2: -1.5 ms);
        # vec3 reads, one address each (1280x720 1 x 1: -2%)
        j = int(0)
        while j < wp.static(lanes):
            cl = wp.min(c0 + j, p.width - 1)
            x = gb_position[row, cl]
            n = gb_normal[row, cl]
            for e in range(3):
                st[e, j] = x[e]
                st[13 + e, j] = n[e]
            j += 1
        covered = int(0)
        j = int(0)
        while j < wp.static(lanes):
            x = wp.vec3(st[0, j], st[1, j], st[2, j])
            xn = wp.max(wp.length(x), 1.0e-30)
            f = tangent_frame(x * (-1.0 / xn))
            for e in range(3):
                st[4 + e, j] = f[e, 0]
                st[7 + e, j] = f[e, 1]
                st[10 + e, j] = f[e, 2]
            st[3, j] = xn
            # the ray angle (tan) of the circle of radius R about x, at most the screen's
            rr = p.radius / xn
            st[16, j] = wp.where(rr < 1.0, wp.min(rr / wp.sqrt(wp.max(1.0 - rr * rr, 1.0e-12)), h.t_cap), h.t_cap)
            st[17, j] = p.radius * p.radius
            covered += wp.where(x[2] < 0.0, 1, 0)
            j += 1
        nsl = wp.where(covered > 0, h.slices, 0)
        q = pattern_row(p, row, c0)
        macc = MAcc()
        rec = Mask()  # the step bits of the word being filled
        if wp.static(record):
            j = int(0)
            while j < wp.static(lanes):  # all words 0 first: a background group walks no slice
                if c0 + j < p.width:
                    for wd in range(out_steps.shape[2]):
                        out_steps[row, c0 + j, wd] = wp.uint32(0)
                j += 1
        sl = int(0)
        while sl < nsl:
            sv = Slice()
            masks = Mask()
            pt0 = pattern[q, sl * h.steps]
            j = int(0)
            while j < wp.static(lanes):
                cp = pt0[CPHI, j]
                sp = pt0[SPHI, j]
                d = wp.vec3(cp * st[4, j] + sp * st[7, j], cp * st[5, j] + sp * st[8, j], cp * st[6, j] + sp * st[9, j])
                xn = st[3, j]
                ax = wp.vec3(st[0, j], st[1, j], st[2, j]) / xn
                # ray e(t) = a + t d: depth D0 + D1 t, column (U0 + U1 t) / depth, row (V0 + V1 t) / depth
                sv[4, j] = -ax[2]
                sv[5, j] = -d[2]
                sv[0, j] = p.sx * ax[0] + p.half_width * sv[4, j]
                sv[1, j] = p.sx * d[0] + p.half_width * sv[5, j]
                sv[2, j] = p.half_height * sv[4, j] - p.sy * ax[1]
                sv[3, j] = p.half_height * sv[5, j] - p.sy * d[1]
                nv = -(st[13, j] * ax[0] + st[14, j] * ax[1] + st[15, j] * ax[2])
                nd = st[13, j] * d[0] + st[14, j] * d[1] + st[15, j] * d[2]
                npl = wp.max(wp.sqrt(nv * nv + nd * nd), 1.0e-30)
                sv[6, j] = nv
                sv[7, j] = nd
                sv[8, j] = npl
                if wp.static(bitmask):
                    sv[9, j] = fast_atan2(nd, nv) - HALF_PI  # angle of sector 0's start, g - pi/2
                else:
                    # horizon cosines start at the tangent plane: cos(g +- pi/2) = -+ sin g
                    sv[9, j] = -nd / npl
                    sv[10, j] = nd / npl
                    sv[13, j] = sv[9, j]
                    sv[14, j] = sv[10, j]
                sv[11, j] = cp
                sv[12, j] = sp
                reach = walk_lengths(p, sv[0, j], sv[1, j], sv[2, j], sv[3, j], sv[4, j], sv[5, j], st[16, j])
                sv[15, j] = reach[0]
                sv[16, j] = reach[1]
                j += 1
            k = int(0)
            while k < h.steps:
                frac = pattern[q, sl * h.steps + k]
                b0 = (sl * h.steps + k) * 2  # side 0's bit, in walk order (side 1: b0 + 1)
                j = int(0)
                # both sides in one lane loop: two independent chains per lane (against a loop per side,
                # 640x360, one thread, AVX2: gtao kernel 33.5 -> 14.6 ms, horizon 41.2 -> 23.2)
                while j < wp.static(lanes):
                    for side in range(2):
                        sgn = float(1 - 2 * side)
                        step_bit = wp.uint32(1) << wp.uint32((b0 + side) % 32)
                        t = sgn * wp.where(side == 0, sv[15, j], sv[16, j]) * frac[FRAC, j]
                        de = sv[4, j] + sv[5, j] * t
                        inv_de = 1.0 / de
                        fc = (sv[0, j] + sv[1, j] * t) * inv_de
                        fr = (sv[2, j] + sv[3, j] * t) * inv_de
                        on_screen = de > 0.0 and fc >= 0.0 and fr >= 0.0 and fc < p.fwidth and fr < p.fheight
                        ic = int(wp.min(wp.where(fc > 0.0, fc, 0.0), p.fwidth - 1.0))
                        ir = int(wp.min(wp.where(fr > 0.0, fr, 0.0), p.fheight - 1.0))
                        kk = ir * p.width + ic
                        inv0 = planes[kk, 0]
                        ig = inv0 + planes[kk, 1] * (fc - float(ic) - 0.5) + planes[kk, 2] * (fr - float(ir) - 0.5)
                        ig = wp.where(ig > 0.0, ig, inv0)
                        ok = on_screen and inv0 > 0.0
                        # p = lambda e at depth g = 1/ig, pushed back in depth by the bias: lambda = (g + bias) / de.
                        # Angles and the test |p - x| < R are scale-free, so everything is taken times
                        # q = ig de > 0: (p - x) . v = xn - lambda -> xn q - u, (p - x) . d -> t u,
                        # u = 1 + bias ig; no division beyond the screen map's
                        qs = wp.where(ok, ig * de, 1.0)
                        u = 1.0 + p.bias * ig
                        xn = st[3, j]
                        fa = xn * qs - u
                        fb = t * u
                        if wp.static(bitmask):
                            bits = occluder_bits(ok, u, ig, planes[kk, 3], h.thickness, qs, xn, t, st[17, j], sv[9, j])
                            if wp.static(record):  # the step covers a sector not yet covered
                                fresh = bits & ~masks[j]
                                rec[j] = rec[j] | wp.where(fresh != wp.uint32(0), step_bit, wp.uint32(0))
                            masks[j] = masks[j] | bits
                        else:
                            fs = fa
                            if wp.static(ao_only):  # gtao: the test against R (and the falloff) thin-compensated
                                fs = fa * thin_stretch(ig, planes[kk, 3], h.thickness)
                            rs2 = fs * fs + fb * fb
                            ok = ok and rs2 < st[17, j] * qs * qs
                            hc = fa / wp.sqrt(wp.max(fa * fa + fb * fb, 1.0e-30))
                            lim = wp.where(side == 0, sv[13, j], sv[14, j])
                            if wp.static(falloff):
                                # weight (R - |p - x|) / (falloff R) = (R q - rho_q) / (falloff R q), in [0, 1]
                                rho_q = wp.sqrt(wp.max(rs2, 1.0e-30))
                                wgt = wp.clamp((p.radius * qs - rho_q) * h.inv_falloff / qs, 0.0, 1.0)
                                hc = lim + (hc - lim) * wgt
                            h0 = sv[9, j]
                            h1 = sv[10, j]
                            cur = wp.where(side == 0, h0, h1)
                            if wp.static(record):  # the step raises the horizon
                                rec[j] = rec[j] | wp.where(ok and hc > cur, step_bit, wp.uint32(0))
                            upd = wp.where(ok, wp.max(cur, hc), cur)
                            sv[9, j] = wp.where(side == 0, upd, h0)
                            sv[10, j] = wp.where(side == 0, h1, upd)
                    j += 1
                if wp.static(record):
                    b = b0 + 1  # the words fill at odd bits
                    if b % 32 == 31 or b == 2 * h.slices * h.steps - 1:
                        j = int(0)
                        while j < wp.static(lanes):
                            if c0 + j < p.width:
                                out_steps[row, c0 + j, b // 32] = rec[j]
                            rec[j] = wp.uint32(0)
                            j += 1
                k += 1
            # the slice's occluded arcs -> Q: sum over their ends of +-J(th). Horizon: [g - pi/2, th_-] and
            # [th_+, g + pi/2], four ends, the limits evaluated as the horizons are so that an open
            # side cancels exactly. Bitmask: the ends of the runs of set sectors, lowest first.
            qa = QAcc()
            ends = int(4)
            if wp.static(bitmask):
                trans = Mask()
                pend = Mask()
                ends = int(0)
                j = int(0)
                while j < wp.static(lanes):
                    m = masks[j]
                    trans[j] = m ^ (m << wp.uint32(1))  # bit i: sector i - 1 and sector i differ
                    pend[j] = m >> wp.uint32(31)  # the last boundary (i = 32) closes a run
                    ends = wp.max(ends, int(wp.bit_count(trans[j])) + int(pend[j]))
                    j += 1
            it = int(0)
            while it < ends:
                j = int(0)
                while j < wp.static(lanes):
                    if wp.static(bitmask):
                        tr = trans[j]
                        has = tr != wp.uint32(0)
                        low = tr & (~tr + wp.uint32(1))
                        i = wp.where(has, int(wp.bit_count(low - wp.uint32(1))), 32)
                        mk = masks[j]
                        # +1 where a run ends (sector i - 1 set), -1 where one starts (sector i set)
                        bit_i = (mk >> wp.uint32(wp.min(i, 31))) & wp.uint32(1)
                        w = wp.where(has, wp.where(bit_i != wp.uint32(0), -1.0, 1.0), float(pend[j]))
                        trans[j] = wp.where(has, tr & (tr - wp.uint32(1)), tr)
                        pend[j] = wp.where(has, pend[j], wp.uint32(0))
                        th = sv[9, j] + float(i) * SECTOR_ANGLE
                        # (cos, sin) of th: the sector base's, rotated by i sectors
                        cb = sv[7, j] / sv[8, j]
                        sb = -sv[6, j] / sv[8, j]
                        c = cb * SECTOR_COS[i] - sb * SECTOR_SIN[i]
                        s = sb * SECTOR_COS[i] + cb * SECTOR_SIN[i]
                    else:
                        sgn = wp.where(it < 2, 1.0, -1.0)
                        hc = wp.where(it < 2, sv[9, j], sv[10, j])
                        lc = sgn * (-sv[7, j]) / sv[8, j]
                        is_lim = (it & 1) != 0
                        c = wp.where(is_lim, lc, hc)
                        s = sgn * wp.sqrt(wp.max(1.0 - c * c, 0.0))
                        th = fast_atan2(s, c)
                        w = wp.where(is_lim, sgn, -sgn)
                    # J_ab(th) = sign(th) (alpha0 th + sum_k A_k sin(k th) + B_k (cos(k th) - 1))
                    sg = wp.where(th < 0.0, -w, w)
                    ck = c
                    sk = s
                    for kk in range(wp.static(kmax)):
                        for e in range(wp.static(nq)):
                            qa[e, j] += sg * (jtab[e, 1 + kk] * sk + jtab[e, 1 + kmax + kk] * (ck - 1.0))
                        cn = ck * c - sk * s
                        sk = sk * c + ck * s
                        ck = cn
                    for e in range(wp.static(nq)):
                        qa[e, j] += sg * jtab[e, 0] * th
                    j += 1
                it += 1
            j = int(0)
            while j < wp.static(lanes):
                cpow = Deg()
                spow = Deg()
                cpow[0] = 1.0
                spow[0] = 1.0
                for e in range(wp.static(degree)):
                    cpow[e + 1] = cpow[e] * sv[11, j]
                    spow[e + 1] = spow[e] * sv[12, j]
                pw = Pows()
                for e in range(wp.static(len(pows))):
                    pw[e] = cpow[pw_c[e]] * spow[pw_s[e]]
                for e in range(wp.static(nm)):
                    macc[e, j] += pw[m_pw[e]] * qa[m_q[e], j]
                j += 1
            sl += 1
        # per pixel: open minus occluded, the moments rotated from (e1, e2, v) to camera space; the
        # stores follow in a loop of their own so that this one stays in SIMD lanes
        ao = Lanes()
        lit = Lit()
        sht = ShT()
        shv = ShV()
        if wp.static(fused):
            lm = light[0]
            lo = light_open[0]
        j = int(0)
        while j < wp.static(lanes):
            f = wp.mat33(st[4, j], st[7, j], st[10, j], st[5, j], st[8, j], st[11, j], st[6, j], st[9, j], st[12, j])
            n = wp.vec3(st[13, j], st[14, j], st[15, j])
            nf = wp.transpose(f) * n
            tt = vec16()
            for a in range(wp.static(nb)):
                for i in range(3):
                    tt[a] += nf[i] * macc[t_m[a, i], j]
            tt = tt * (-h.inv_slices)
            ao[j] = 1.0 + tt[0]
            ct = sh_zonal_rotate(open_t, n, wp.static(bands))
            if wp.static(fused):
                mm = rotated_monomials(f, tt, wp.static(bands))
                rad = wp.vec3(0.0)
                for a in range(wp.static(nb)):
                    rad += mm[a] * wp.vec3(lm[a, 0], lm[a, 1], lm[a, 2]) + ct[a] * wp.vec3(lo[a, 0], lo[a, 1], lo[a, 2])
                lit[0, j] = rad[0]
                lit[1, j] = rad[1]
                lit[2, j] = rad[2]
                lit[3, j] = ao[j]
            else:
                if wp.static(not ao_only):
                    ct = ct + sh_from_monomials(rotated_monomials(f, tt, wp.static(bands)), wp.static(bands))
                for a in range(wp.static(nb)):
                    sht[a, j] = ct[a]
                if wp.static(nbv > 0):
                    tv = vec16()
                    for a in range(wp.static(nbv)):
                        tv[a] = macc[v_m[a], j]
                    tv = tv * (-PI * h.inv_slices)
                    cv = sh_zonal_rotate(open_v, n, wp.static(bands_v)) + sh_from_monomials(
                        rotated_monomials(f, tv, wp.static(bands_v)), wp.static(bands_v))
                    for a in range(wp.static(nbv)):
                        shv[a, j] = cv[a]
            j += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < p.width:
                shaded = st[2, j] < 0.0
                if wp.static(fused):
                    out_lit[row, col] = wp.where(shaded, wp.vec4(lit[0, j], lit[1, j], lit[2, j], lit[3, j]),
                                                 wp.vec4(0.0))
                else:
                    out_ao[row, col] = wp.where(shaded, wp.clamp(ao[j], 0.0, 1.0), 0.0)
                    if wp.static(not ao_only):
                        o = vec16()
                        for a in range(wp.static(nb)):
                            o[a] = sht[a, j]
                        out_sht[row, col] = wp.where(shaded, o, vec16())
                    if wp.static(nbv > 0):
                        o = vec16()
                        for a in range(wp.static(nbv)):
                            o[a] = shv[a, j]
                        out_shv[row, col] = wp.where(shaded, o, vec16())
            j += 1

    tag = variant_tag(bitmask, bands, bands_v, fused, ao_only, falloff) + ("_rec" if record else "")
    module = lane_module(f"{__name__}.{tag}", lanes, interleaved_options(lanes))
    key = f"sample_slices_{tag}_{lanes}"
    return wp.Kernel(sample_slices, key=key, module=wp.get_module(module))


def variant_tag(bitmask: bool, bands: int, bands_v: int, fused: bool, ao_only: bool, falloff: bool) -> str:
    """The name of one kernel variant, and of the Warp module it is built in: each variant compiles on
    first use, alone (a process builds only what it runs)."""
    kind = ("vbao" if bitmask else "gtao") if ao_only else ("bitmask" if bitmask else "horizon")
    return f"{kind}_b{bands}_v{bands_v}" + ("_lit" if fused else "") + ("_falloff" if falloff else "")


@functools.cache
def sampler(lanes: int, bitmask: bool, bands: int, bands_v: int, fused: bool, ao_only: bool,
            falloff: bool = False, record: bool = False) -> wp.Kernel:
    return _make_sampler(lanes, bitmask, bands, bands_v, fused, ao_only, falloff and not bitmask, record)


def step_words(settings: Settings) -> int:
    """uint32 words per pixel of the slice walk's step bits: one bit per (slice, step, side)."""
    return -(-2 * settings.slices * settings.steps // 32)


def slice_occlusion(gbuffer: GBuffer, frame: Frame, settings: Settings, bitmask: bool, ao_only: bool) -> OcclusionResult:
    """The slice walk's outputs, as ``sshao.sshao`` makes them (ao, shT, shV, or the fused ``lit``); with
    `ao_only` (GTAO, VBAO) ao and, where the frame wants SH, shV to band 1 for the bent normal."""
    device = gbuffer.device
    lanes = pixel_lanes(device)
    fused = frame.fused_light is not None and not ao_only
    bands = 1 if ao_only else settings.bands
    want_shv = frame.want_shv and not fused
    bands_v = (2 if ao_only else bands) if want_shv else 0
    params = derive_params(settings, frame, lanes)
    hp = horizon_params(settings, frame, params)
    table = cached_horizon_table(settings, lanes, device)
    shape = gbuffer.shape
    one = (1, 1)  # placeholder for an output this mode does not write
    res = OcclusionResult(ao=buffers.empty(one if fused else shape, float, device), bands=max(bands, bands_v),
                          shV=buffers.empty(shape if bands_v else one, vec16, device),
                          shT=buffers.empty(shape if not (fused or ao_only) else one, vec16, device),
                          lit=buffers.empty(shape if fused else one, wp.vec4, device),
                          steps=buffers.empty((*shape, step_words(settings)) if frame.record_steps else (1, 1, 1),
                                              wp.uint32, device))
    light = fused_light_matrix(frame.fused_light, bands) if fused else np.zeros((0, 3))
    light_open = frame.fused_light if fused else np.zeros((0, 3))
    t0 = time.perf_counter()
    planes = walk_planes(gbuffer, settings)
    launch_rows(sampler(lanes, bitmask, bands, bands_v, fused, ao_only, settings.falloff > 0.0, frame.record_steps),
                shape, [params, hp, gbuffer.position, gbuffer.sh_normal, planes,
                        table, light_matrix(light, device), light_matrix(light_open, device), res.ao, res.shV, res.shT,
                        res.lit, res.steps], device, lanes, column_major=lanes > 1)
    if fused:
        res.ao = res.shT = None
    else:
        res.lit = None
    if ao_only:
        res.shT = None
    if not bands_v:
        res.shV = None
    if not frame.record_steps:
        res.steps = None
    wp.synchronize_device(device)
    res.timings["sample"] = time.perf_counter() - t0
    return res


# The walks whose samples read an exit depth: the bitmask's back ends, gtao's thin-occluder test.
EXIT_READERS = ("sshao_bitmask", "vbao", "gtao")


def reads_exit_layer(settings: Settings) -> bool:
    """Whether `settings`' occlusion reads ``GBuffer.exit``: an EXIT_READERS walk with ``exit_layer``."""
    return settings.exit_layer and estimator_of(settings.method, settings.visibility) in EXIT_READERS


def walk_planes(gbuffer: GBuffer, settings: Settings) -> wp.array:
    """The walk's `planes`: for EXIT_READERS the (H * W, 4) rows of plane and exit depth,
    ``GBuffer.exit`` with ``exit_layer``, else with no exits (``raster.plane_rows``); for the other
    walks ``GBuffer.plane``."""
    if estimator_of(settings.method, settings.visibility) not in EXIT_READERS:
        return gbuffer.plane
    return gbuffer.exit if settings.exit_layer else plane_rows(gbuffer)


def gtao(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    """GTAO: ao (and the bent normal's shV) from per-slice horizons, shaded like SSAO."""
    return slice_occlusion(gbuffer, frame, settings, bitmask=False, ao_only=True)


def vbao(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    """Visibility-bitmask AO: ao (and the bent normal's shV) from 32 sectors per slice, shaded like SSAO."""
    return slice_occlusion(gbuffer, frame, settings, bitmask=True, ao_only=True)
