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
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..camera import Camera
from ..sampling import interleaved_pattern
from ..settings import Settings
from ..sh import clamped_cosine_zonal, hemisphere_zonal, vec16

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
    stride: int  # pattern entries per set: samples padded to a multiple of SIMD_LANES
    bands: int
    interleave: int
    two_pi_over_n: float
    open_v: wp.vec4  # zonal coefficients of the open hemisphere
    open_t: wp.vec4  # zonal coefficients of the clamped cosine / pi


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
    # sampling kernel and returns `lit` instead of shT (for frames whose SH buffers nobody reads)
    fused_light: np.ndarray | None = None


@dataclass
class OcclusionResult:
    """Per-pixel outputs, (height, width) Warp arrays, camera space, 0 on empty pixels.

    ao        float32  ambient occlusion in [0, 1] (1 = open)
    shV, shT  vec16    SH of V and of the transfer T = V max(0, n.w)/pi; entries >= bands^2 are 0
    radiance  vec3     set by methods that shade per sample (ssdo, reference); else None
    lit       vec4     SSSHO with ``Frame.fused_light``: (shT . L as RGB, shT_0 / Y0), unclamped; else None
    """
    ao: wp.array
    bands: int
    shV: wp.array | None = None
    shT: wp.array | None = None
    radiance: wp.array | None = None
    lit: wp.array | None = None
    timings: dict = field(default_factory=dict)


def zonal_vec4(z: np.ndarray) -> wp.vec4:
    out = np.zeros(4, np.float32)
    out[: len(z)] = z
    return wp.vec4(*out)


def derive_params(settings: Settings, frame: Frame) -> OcclusionParams:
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
    p.stride = padded_samples(settings.samples)
    p.bands = settings.bands
    p.interleave = int(settings.interleave)
    p.two_pi_over_n = 2.0 * math.pi / settings.samples
    p.open_v = zonal_vec4(hemisphere_zonal(settings.bands))
    p.open_t = zonal_vec4(clamped_cosine_zonal(settings.bands))
    return p


_PATTERN_CACHE: dict = {}

# Each set of the pattern table is padded to a multiple of this many entries with samples at
# distance 0 and weight 0: the point x itself, which lies on its own depth plane and is never
# occluded (the bias), so they count nowhere. A sample loop then never leaves a scalar remainder
# (figure1 1280x720, 12 samples: SSSHO kernel 78 -> 54 ms).
SIMD_LANES = 8


def padded_samples(samples: int) -> int:
    return -(-int(samples) // SIMD_LANES) * SIMD_LANES


# Rows of the pattern table (``upload_pattern``): tangent-space direction, distance fraction of R, and
# the cosine weight c_i normalised per set. Structure of arrays, so that the CPU sample loops load
# plain floats and run in SIMD lanes.
PAT_X, PAT_Y, PAT_Z, PAT_R, PAT_C = 0, 1, 2, 3, 4


def pattern_arrays(samples: int, seed: int, device, distances: str = "volume") -> wp.array:
    """The seeded 4x4 interleaved pattern on the device (``upload_pattern``), cached per
    (N, seed, distances, device)."""
    key = (samples, seed, distances, str(wp.get_device(device)))
    if key not in _PATTERN_CACHE:
        pat = interleaved_pattern(samples, seed)
        if distances == "sphere":
            pat[..., 3] = 1.0
        _PATTERN_CACHE[key] = upload_pattern(pat, device)
    return _PATTERN_CACHE[key]


def upload_pattern(pattern: np.ndarray, device) -> wp.array:
    """(S, N, 4) pattern (direction xyz, distance fraction) -> (5, S * Np) float32 device table with
    rows PAT_X..PAT_C; sample i of set s is column s * Np + i, Np = padded_samples(N)."""
    pat = np.asarray(pattern, np.float64)
    sets, n = pat.shape[:2]
    cos = pat[..., 2]
    table = np.zeros((5, sets, padded_samples(n)), np.float32)
    table[PAT_Z, :, n:] = 1.0  # padding: direction +n, distance 0, weight 0
    table[:4, :, :n] = np.moveaxis(pat, 2, 0)
    table[PAT_C, :, :n] = cos / cos.sum(axis=1, keepdims=True)
    return wp.array(table.reshape(5, -1), dtype=float, device=device)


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
def pattern_set(p: OcclusionParams, row: int, col: int) -> int:
    if p.interleave != 0:
        return (row % 4) * 4 + (col % 4)
    return 0


@wp.func(inline=True)
def sample_occluded(p: OcclusionParams, planes: wp.array2d(dtype=float), s: wp.vec3, near_limit: float) -> float:
    """Paper step 2: project the sample point s to the screen and compare with the G-buffer there.
    1.0 when the G-buffer surface is closer to the camera than s (by more than the bias) and, with
    the range check, at most R closer than the shaded point x (a depth range check: a 3D distance
    check |g - x| < R would wrongly drop walls whose visible point along the sample's line of sight
    is farther than R, while the ray from x to s crosses them within R); else 0.0. Off screen,
    behind the camera, background or not a number: 0.0 (no information, counted open).
    `near_limit`: depth(x) - R with the range check, else -1 (the check always passes).

    The G-buffer depth is read at the sample's exact sub-pixel position from the pixel's depth plane
    (``GBuffer.plane``) instead of at the pixel centre: on a surface seen at a grazing angle the
    half-pixel offset would otherwise put the surface in front of samples just above it.

    Branch-free on purpose: every lane computes every test and reads a clamped, valid pixel, so
    the CPU compiler runs the sample loops in SIMD lanes (``parallel.SIMD_OPTIONS``); a data-dependent
    branch per sample would also mispredict about as often as samples are occluded."""
    ds = -s[2]
    inv_ds = 1.0 / ds  # the loop's one division: the depth tests below compare inverse depths
    fc = p.half_width + s[0] * inv_ds * p.sx
    fr = p.half_height - s[1] * inv_ds * p.sy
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
def near_limit(p: OcclusionParams, x: wp.vec3) -> float:
    """The range check's bound for shaded point x (``sample_occluded``)."""
    return wp.where(p.range_check != 0, -x[2] - p.radius, -1.0)


K0_INV = wp.constant(1.0 / (0.5 * math.sqrt(1.0 / math.pi)))  # 1 / Y0: ao = shT_0 / Y0
