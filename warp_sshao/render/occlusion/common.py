"""What every occlusion method shares: derived kernel parameters, the per-frame context, the result
buffers, and the one screen-space occlusion test (paper step 2) used by SSAO, SSDO and SSSHO.

Estimators (uniform hemisphere directions w_i of one pattern set, tangent frame around the shading
normal n, cos_i = n . w_i):
    shV_k = H_k(n) - (2 pi / N) sum_{occluded i} Y_k(w_i)
    shT_k = C_k(n) - sum_{occluded i} c_i Y_k(w_i),   c_i = cos_i / sum_j cos_j
H(n) and C(n) are the exact projections of the open hemisphere and of the clamped cosine / pi,
rotated to n (zonal harmonics). Writing the estimate as "open minus occluded" (a control variate) is
exact for unoccluded pixels, and the normalised weights c_i make ao = shT_0 / Y0 = 1 - sum c_i lie
in [0, 1] for any N.

Pixel lanes (CPU): a kernel thread shades ``lanes`` consecutive pixels of a row, sample loop outside,
lanes inside, so that clang's loop vectorizer runs the lanes (not the samples) in SIMD registers, as a
GPU's SIMT does, and every per-pixel sum stays in a register of its own: no horizontal reductions. On
CUDA ``lanes`` is 1. ``lane_column`` loads one lane's screen map and frame; ``pattern_table`` lays each
method's per-sample rows out so that sample i of all lanes is one contiguous load.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ...sampling import PATTERN_SETS, interleaved_pattern, tangent_frame
from ...scene.camera import Camera
from ...settings import Settings
from ...sh import monomial_matrix_np, vec16

wp.set_module_options({"enable_backward": False})  # funcs and structs only: they compile into the callers' modules

# Depth bias of the occlusion test as a fraction of R: a sample must be this much behind the
# G-buffer surface to count, which keeps flat tessellated surfaces from occluding themselves.
DEPTH_BIAS = 0.01


@wp.struct
class OcclusionParams:
    """Derived per-frame parameters seen by the occlusion kernels."""
    width: int
    height: int
    fwidth: float  # width and height as floats, and their halves (the screen centre)
    fheight: float
    half_width: float
    half_height: float
    sx: float  # pixels per unit of x/(-z)
    sy: float
    tan_x: float
    tan_y: float
    radius: float  # R, camera space == world units (the view is a rigid transform)
    bias: float
    range_check: int
    samples: int
    phases: int  # column phases of the pattern table (``pattern_table``)
    bands: int
    open_v: vec16  # tangent-frame moments (``tangent_moments_np``) of the open hemisphere
    open_t: vec16  # and of the clamped cosine / pi


@dataclass
class Frame:
    """Everything an occlusion method needs beside the G-buffer, for one frame."""
    camera: Camera
    radius: float
    light_sh: np.ndarray  # (bands^2, 3) lighting SH in camera space
    scene: object = None  # raster.DeviceScene (ray-traced methods)
    lighting: object = None  # lights.Lighting (reference)
    world_to_camera: np.ndarray | None = None  # 3x3 view rotation
    progress: bool = False
    scene_extent: float | None = None  # bounding-box diagonal: the sample distance when R is infinite
    want_shv: bool = True  # shading needs only shT; shV is for outputs (EXR, bent normal, inspection)
    # (bands^2, 3) camera-space lighting SH with the low-pass folded in: SSSHO then shades in its
    # sampling kernel and returns `lit` instead of ao, shT and shV (frames whose SH buffers nobody reads)
    fused_light: np.ndarray | None = None
    # the screen-space bounce (render.indirect) replays the samples or steps that found occlusion:
    # the direct pass records which (``OcclusionResult.steps``)
    record_steps: bool = False


@dataclass
class OcclusionResult:
    """Per-pixel outputs, (height, width) Warp arrays, camera space, 0 on empty pixels.

    ao        float32  ambient occlusion in [0, 1] (1 = open); None from SSSHO with ``Frame.fused_light``
    shV, shT  vec16    SH of V and of the transfer T = V max(0, n.w)/pi; entries >= bands^2 are 0
    radiance  vec3     set by methods that shade per sample (ssdo, reference); else None
    lit       vec4     SSSHO with ``Frame.fused_light``: (shT . L as RGB, shT_0 / Y0), unclamped; else None
    indirect  vec3     the one bounce alone (``Settings.indirect`` on; docs/method.md, "Indirect light");
                       ``render`` adds it to the direct light; else None
    steps     uint32   (H, W, words) with ``Frame.record_steps``: bit b set where sample b (points) or
                       step b of the slice walk (bit (slice * steps + step) * 2 + side; bitmask: it
                       covers a sector not yet covered, horizon: it raises the horizon) found
                       occlusion, in the walk's order; else None
    """
    ao: wp.array | None
    bands: int
    shV: wp.array | None = None
    shT: wp.array | None = None
    radiance: wp.array | None = None
    lit: wp.array | None = None
    indirect: wp.array | None = None
    steps: wp.array | None = None
    timings: dict = field(default_factory=dict)


# Moments of the open terms H and C in the tangent frame, (1, x, y, z, xx, xy, xz, yy, yz, xxx, xxy,
# xyy, yyy, xxz, xyz, yyz) as in ``tangent_moments_np``: the integrals over the upper hemisphere
# of w^a times 1 (H) or times cos(theta)/pi (C). int z^k dw = 2 pi/(k+1); x^2 and y^2 share what z^2
# leaves. The SH of degree < L depend only on the moments of degree < L, so these give H(n) and C(n)
# exactly, as the zonal projections would.
OPEN_V_MOMENTS = np.array([2 * math.pi, 0, 0, math.pi, 2 * math.pi / 3, 0, 0, 2 * math.pi / 3, 0,
                           0, 0, 0, 0, math.pi / 4, 0, math.pi / 4])
OPEN_T_MOMENTS = np.array([1.0, 0, 0, 2 / 3, 1 / 4, 0, 0, 1 / 4, 0, 0, 0, 0, 0, 2 / 15, 0, 2 / 15])


def zonal_vec4(z: np.ndarray) -> wp.vec4:
    out = np.zeros(4, np.float32)
    out[: len(z)] = z
    return wp.vec4(*out)


def moments_vec16(m: np.ndarray, bands: int) -> vec16:
    out = np.zeros(16, np.float32)
    out[: bands * bands] = m[: bands * bands]
    return vec16(*out)


def derive_params(settings: Settings, frame: Frame, lanes: int = 1) -> OcclusionParams:
    cam = frame.camera
    p = OcclusionParams()
    p.width, p.height = cam.width, cam.height
    p.fwidth, p.fheight = float(cam.width), float(cam.height)
    p.half_width, p.half_height = 0.5 * cam.width, 0.5 * cam.height
    p.tan_y = cam.tan_half_fov
    p.tan_x = cam.tan_half_fov * cam.aspect
    p.sx = cam.width / (2.0 * p.tan_x)
    p.sy = cam.height / (2.0 * p.tan_y)
    r = float(frame.radius)
    # An infinite radius still needs finite sample distances on screen: the scene's extent (points
    # farther than the whole scene cannot land behind any of it), else the view's far plane.
    extent = frame.scene_extent if frame.scene_extent and math.isfinite(frame.scene_extent) else float(cam.far)
    p.radius = r if math.isfinite(r) else min(extent, float(cam.far))
    # the bias of the default radius (10% of the scene's diagonal) when R is infinite
    p.bias = DEPTH_BIAS * (p.radius if math.isfinite(r) else 0.1 * p.radius)
    p.range_check = int(settings.range_check and math.isfinite(r))
    p.samples = settings.samples
    p.phases = pattern_phases(lanes)
    p.bands = settings.bands
    p.open_v = moments_vec16(OPEN_V_MOMENTS, settings.bands)
    p.open_t = moments_vec16(OPEN_T_MOMENTS, settings.bands)
    return p


_PATTERN_CACHE: dict = {}


def seeded_pattern(settings: Settings) -> np.ndarray:
    """The seeded 4x4 interleaved pattern (sampling.interleaved_pattern), (16, N, 4), with the
    settings' distance mode ("sphere": every sample at distance R)."""
    pat = interleaved_pattern(settings.samples, settings.seed)
    if settings.distances == "sphere":
        pat[..., 3] = 1.0
    return pat


def sample_rows(pattern: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample quantities of a pattern (S, N, 4), each (S, N) float64: the offset of the sample point
    from x in units of R in the tangent frame ("ox", "oy", "oz": direction times distance fraction), the
    unit direction ("dx", "dy", "dz"), and the cosine weight c_i normalised per set ("c")."""
    pat = np.asarray(pattern, np.float64)
    cos = pat[..., 2]
    rows = {"dx": pat[..., 0], "dy": pat[..., 1], "dz": pat[..., 2], "c": cos / cos.sum(axis=1, keepdims=True)}
    rows.update({"o" + a: rows["d" + a] * pat[..., 3] for a in "xyz"})
    return rows


def pattern_phases(lanes: int) -> int:
    """Column phases of the 4x4 pattern that a lane group can start on: 1 when ``lanes`` is a multiple
    of 4 (every group starts on column phase 0), else 4."""
    return 1 if lanes % 4 == 0 else 4


def pattern_table(rows: np.ndarray, interleave: bool, lanes: int, device) -> wp.array:
    """(R, S, N) per-sample rows of S pattern sets -> (4 * phases, N) device array of mat(R, lanes).
    Entry [q, i], column j holds sample i of the set that lane j of a group on table row q
    (``pattern_row``) uses: set (row % 4) * 4 + (col % 4) with col = group start + j, or set 0 without
    interleave. S is 16 (interleaved) or 1 (one set for every pixel)."""
    rows = np.asarray(rows, np.float64)
    n_rows, sets, n = rows.shape
    if interleave and sets != PATTERN_SETS:
        raise ValueError(f"an interleaved pattern has {PATTERN_SETS} sets, got {sets}")
    phases = pattern_phases(lanes)
    table = np.zeros((4 * phases, n, n_rows, lanes), np.float32)
    for q in range(4 * phases):  # small tables: at most 16 x lanes set assignments
        rs, ph = divmod(q, phases)
        for j in range(lanes):
            s = rs * 4 + (ph + j) % 4 if interleave else 0
            table[q, :, :, j] = rows[:, s, :].T
    dtype = wp.types.matrix(shape=(n_rows, lanes), dtype=wp.float32)
    return wp.array(table, dtype=dtype, device=device)


def block_table(rows: np.ndarray, interleave: bool, lanes: int, block: int, device) -> wp.array:
    """``pattern_table``'s layout cut into blocks of `block` lanes, one vector per row and block:
    (4 * phases, N, R * lanes / block) array of vector(block), entry [q, i, r * (lanes / block) + b]
    holding lanes b * block .. (b + 1) * block - 1 of row r. A kernel reads one row of one block
    with one vector load, where an entry of ``pattern_table`` is a whole matrix, which is copied on
    every read (a call to memcpy beyond 256 bytes on x86-64)."""
    rows = np.asarray(rows, np.float64)
    n_rows, _sets, n = rows.shape
    table = pattern_table(rows, interleave, lanes, "cpu").numpy()  # (4 * phases, n, R, lanes)
    blocks = table.reshape(table.shape[0], n, n_rows * (lanes // block), block)
    return wp.array(np.ascontiguousarray(blocks), dtype=wp.types.vector(length=block, dtype=wp.float32),
                    device=device)


def cached_table(key: tuple, settings: Settings, lanes: int, device, make_rows, block: int | None = None) -> wp.array:
    """``pattern_table`` (with `block`: ``block_table``) of make_rows(seeded_pattern(settings)), cached
    per method key, pattern settings, lane count, block and device."""
    full = (key, settings.samples, settings.seed, settings.distances, bool(settings.interleave), lanes, block,
            str(wp.get_device(device)))
    if full not in _PATTERN_CACHE:
        rows = make_rows(seeded_pattern(settings))
        _PATTERN_CACHE[full] = (pattern_table(rows, settings.interleave, lanes, device) if block is None else
                                block_table(rows, settings.interleave, lanes, block, device))
    return _PATTERN_CACHE[full]


# Rows of the lane state (``lane_state_type``, one column per lane; ``lane_column``): the pixel's
# screen map: a sample x + R F o (o its tangent-frame offset in units of R) lands at column u / d and
# row v / d at depth d, with u, v, d affine in o: (u0, U) rows MU..MU+3, (v0, V) MV..MV+3, (d0, D)
# MD..MD+3. The map folds R, the frame and the projection once per pixel; the loop then takes 9
# multiply-adds and 2 multiplies per sample where x + F (R o) and the projection took 17 operations
# and 5 more registers (figure1 1280x720, 16 samples, in-process A/B runs of 31-41 interleaved
# repetitions: SSAO kernel -6.5% and -7.7%, SSSHO -2% and -6%, SSDO -4.5%; every output bit-identical
# there). Then the range check's bound (MNEAR), and the tangent frame (MF..MF+8, row-major), which
# SSDO's directions and SSSHO's per-pixel rotation read.
MU, MV, MD, MNEAR, MF = 0, 4, 8, 12, 13
MAP_ROWS = 13  # without the frame (SSAO)
MAP_FRAME_ROWS = 22


def lane_state_type(lanes: int, rows: int):
    return wp.types.matrix(shape=(rows, lanes), dtype=wp.float32)


def lane_views(gbuffer) -> list:
    """The G-buffer's position and shading normal as (H, W, 3) float views, ``lane_column``'s inputs."""
    return [gbuffer.position.view(float), gbuffer.sh_normal.view(float)]


def light_vectors(light_sh: np.ndarray, device) -> wp.array:
    """(3,) vec16: the R, G, B lighting SH vectors (camera space), zero-padded to 16."""
    out = np.zeros((3, 16), np.float32)
    out[:, : light_sh.shape[0]] = np.asarray(light_sh, np.float32).T
    return wp.array(out, dtype=vec16, device=device)


LightMatrix = wp.types.matrix(shape=(16, 3), dtype=wp.float32)


def light_matrix(light_sh: np.ndarray, device) -> wp.array:
    """(1,) mat(16, 3): the lighting SH, one RGB row per coefficient, zero-padded to 16 rows. Kernels
    load it once into registers (a struct load inside a sample loop would keep it scalar)."""
    out = np.zeros((1, 16, 3), np.float32)
    out[0, : light_sh.shape[0]] = light_sh
    return wp.array(out, dtype=LightMatrix, device=device)


@wp.func(inline=True)
def near_limit(p: OcclusionParams, x: wp.vec3) -> float:
    """The range check's bound for shaded point x (``occluded_at``)."""
    return wp.where(p.range_check != 0, -x[2] - p.radius, -1.0)


@wp.func(inline=True)
def pattern_row(p: OcclusionParams, row: int, c0: int) -> int:
    """Row of the pattern table (``pattern_table``) for the lane group of `row` starting at column c0."""
    return (row % 4) * p.phases + c0 % p.phases


LaneColumn = wp.types.vector(length=MAP_FRAME_ROWS, dtype=wp.float32)


@wp.func(inline=True)
def lane_column_of(p: OcclusionParams, x: wp.vec3, n: wp.vec3) -> LaneColumn:
    """One lane's column of the lane state (rows ``MU``..``MF`` + 8) for the point x with shading normal
    n: the screen map d = -s_z, u = sx s_x + (W/2) d, v = (H/2) d - sy s_y of s = x + R F o, the range
    check's bound and the frame."""
    f = tangent_frame(n)
    d0 = -x[2]
    d = wp.vec3(f[2, 0], f[2, 1], f[2, 2]) * (-p.radius)
    u = wp.vec3(f[0, 0], f[0, 1], f[0, 2]) * (p.radius * p.sx) + d * p.half_width
    v = d * p.half_height - wp.vec3(f[1, 0], f[1, 1], f[1, 2]) * (p.radius * p.sy)
    return LaneColumn(p.sx * x[0] + p.half_width * d0, u[0], u[1], u[2],
                      p.half_height * d0 - p.sy * x[1], v[0], v[1], v[2],
                      d0, d[0], d[1], d[2], near_limit(p, x),
                      f[0, 0], f[0, 1], f[0, 2], f[1, 0], f[1, 1], f[1, 2], f[2, 0], f[2, 1], f[2, 2])


@wp.func(inline=True)
def lane_column(p: OcclusionParams, position: wp.array3d(dtype=float), normal: wp.array3d(dtype=float),
                row: int, col: int) -> LaneColumn:
    """``lane_column_of`` for pixel (row, col), loaded from the G-buffer's float views (H, W, 3)
    (``lane_views``: loads of whole vec3 structs would keep the lane loop scalar). Columns past the
    image's edge repeat its last pixel (their results are never stored). The lane kernels load a
    group's inputs first (``lane_inputs_type``) and call ``lane_column_of`` in a loop of its own."""
    c = wp.min(col, p.width - 1)
    return lane_column_of(p, wp.vec3(position[row, c, 0], position[row, c, 1], position[row, c, 2]),
                          wp.vec3(normal[row, c, 0], normal[row, c, 1], normal[row, c, 2]))


def lane_inputs_type(lanes: int):
    """(6, lanes): each lane's position and shading normal. The lane kernels load them in a loop of
    their own, then compute the lane state from it: loads through Warp's runtime strides are gathers,
    which on AVX2 CPUs whose gathers are slow (AMD Zen) clang's cost model keeps scalar, and with them
    the whole loop, division included (the SSAO kernel spent 15% of its time filling the lane state)."""
    return wp.types.matrix(shape=(6, lanes), dtype=wp.float32)


@wp.func(inline=True)
def occluded_at(p: OcclusionParams, planes: wp.array2d(dtype=float), fc: float, fr: float, ds: float,
                near_limit: float) -> float:
    """Paper step 2: compare a sample that projects to pixel position (fc, fr) (column, row, in pixels
    from the top-left corner) at depth ds with the G-buffer there.
    1.0 when the G-buffer surface is closer to the camera than the sample (by more than the bias)
    and, with the range check, at most R closer than the shaded point x (a depth range check: a 3D
    distance check |g - x| < R would wrongly drop walls whose visible point along the sample's line of
    sight is farther than R, while the ray from x to the sample crosses them within R); else 0.0. Off screen,
    behind the camera, background or not a number: 0.0 (no information, counted open).
    `near_limit`: depth(x) - R with the range check, else -1 (the check always passes).

    The G-buffer depth is read at the sample's exact sub-pixel position from the pixel's depth plane
    (``GBuffer.plane``) instead of at the pixel centre: on a surface seen at a grazing angle the
    half-pixel offset would otherwise put the surface in front of samples just above it.

    Branch-free on purpose: every lane computes every test and reads a clamped, valid pixel, so
    the CPU compiler runs the pixel-lane loops in SIMD registers (``parallel.SIMD_OPTIONS``); a data-dependent
    branch per sample would also mispredict about as often as samples are occluded."""
    on_screen = ds > 0.0 and fc >= 0.0 and fr >= 0.0 and fc < p.fwidth and fr < p.fheight
    # clamp to a valid pixel (NaN -> 0) so that the read is safe in every lane
    ic = int(wp.min(wp.where(fc > 0.0, fc, 0.0), p.fwidth - 1.0))
    ir = int(wp.min(wp.where(fr > 0.0, fr, 0.0), p.fheight - 1.0))
    k = ir * p.width + ic
    inv0 = planes[k, 0]
    inv = inv0 + planes[k, 1] * (fc - float(ic) - 0.5) + planes[k, 2] * (fr - float(ir) - 0.5)
    inv = wp.where(inv > 0.0, inv, inv0)
    # occluded iff depth_g = 1/inv < ds - bias, i.e. inv * (ds - bias) > 1 (inv > 0); the range
    # check drops occluders with depth_g < depth_x - R, i.e. inv * (depth_x - R) > 1
    hit = on_screen and inv0 > 0.0 and inv * (ds - p.bias) > 1.0 and inv * near_limit <= 1.0
    return wp.where(hit, 1.0, 0.0)


@wp.func(inline=True)
def mapped_occluded(p: OcclusionParams, planes: wp.array2d(dtype=float), u: wp.vec4, v: wp.vec4, d: wp.vec4,
                    near_limit: float, o: wp.vec3) -> float:
    """``occluded_at`` for the sample at tangent-frame offset o through a pixel's screen map
    (``lane_column``: u, v, d its rows MU, MV, MD)."""
    ds = d[0] + d[1] * o[0] + d[2] * o[1] + d[3] * o[2]
    inv_ds = 1.0 / ds  # the loop's one division: the depth tests compare inverse depths
    fc = (u[0] + u[1] * o[0] + u[2] * o[1] + u[3] * o[2]) * inv_ds
    fr = (v[0] + v[1] * o[0] + v[2] * o[1] + v[3] * o[2]) * inv_ds
    return occluded_at(p, planes, fc, fr, ds, near_limit)


K0_INV = wp.constant(1.0 / (0.5 * math.sqrt(1.0 / math.pi)))  # 1 / Y0: ao = shT_0 / Y0


def fused_light_matrix(light_sh: np.ndarray, bands: int) -> np.ndarray:
    """(bands^2, 3) B with shT . L = sum_j m_j B_j for the monomial sums m of shT
    (``sh.rotated_monomials``): the constants of ``sh_from_monomials`` folded into the lighting."""
    return monomial_matrix_np(bands).T @ np.asarray(light_sh, np.float64)[: bands * bands]
