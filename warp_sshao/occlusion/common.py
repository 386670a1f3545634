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
from ..raster import GBuffer
from ..sampling import interleaved_pattern
from ..settings import Settings
from ..sh import clamped_cosine_zonal, hemisphere_zonal, vec16

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time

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
    p.bands = settings.bands
    p.interleave = int(settings.interleave)
    p.two_pi_over_n = 2.0 * math.pi / settings.samples
    p.open_v = zonal_vec4(hemisphere_zonal(settings.bands))
    p.open_t = zonal_vec4(clamped_cosine_zonal(settings.bands))
    return p


_PATTERN_CACHE: dict = {}


def pattern_arrays(samples: int, seed: int, device, distances: str = "volume") -> tuple[wp.array, wp.array]:
    """The 4x4 interleaved pattern on the device: (16, N) vec4 (tangent direction xyz, distance
    fraction) and (16, N) float cosine weights c_i normalised per set. Cached per (N, seed, device)."""
    key = (samples, seed, distances, str(wp.get_device(device)))
    if key not in _PATTERN_CACHE:
        pat = interleaved_pattern(samples, seed)
        if distances == "sphere":
            pat[..., 3] = 1.0
        _PATTERN_CACHE[key] = upload_pattern(pat, device)
    return _PATTERN_CACHE[key]


def upload_pattern(pattern: np.ndarray, device) -> tuple[wp.array, wp.array]:
    """(S, N, 4) pattern -> device arrays (pattern, per-set normalised cosine weights)."""
    pat = np.ascontiguousarray(pattern, np.float32)
    cos = pat[..., 2].astype(np.float64)
    weights = (cos / cos.sum(axis=1, keepdims=True)).astype(np.float32)
    return wp.array(pat, dtype=wp.vec4, device=device), wp.array(weights, dtype=float, device=device)


def light_vectors(light_sh: np.ndarray, device) -> wp.array:
    """(3,) vec16: the R, G, B lighting SH vectors (camera space), zero-padded to 16."""
    out = np.zeros((3, 16), np.float32)
    out[:, : light_sh.shape[0]] = np.asarray(light_sh, np.float32).T
    return wp.array(out, dtype=vec16, device=device)


@wp.func(inline=True)
def pattern_set(p: OcclusionParams, row: int, col: int) -> int:
    if p.interleave != 0:
        return (row % 4) * 4 + (col % 4)
    return 0


@wp.kernel
def fit_depth_planes(row0: int, p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3),
                     gb_geo_normal: wp.array2d(dtype=wp.vec3), out_plane: wp.array2d(dtype=wp.vec3)):
    """Per pixel, inverse depth of its triangle's plane as an affine function of the screen position:
    (1/depth at the pixel centre, d/dcol, d/drow). For a plane n.x = n.P the point on the ray
    (x tan_x, y tan_y, -1) t has 1/t = (n.(x tan_x, y tan_y, -1)) / (n.P), affine in x and y."""
    r, col = wp.tid()
    row = row0 + r
    x = gb_position[row, col]
    if x[2] >= 0.0:
        out_plane[row, col] = wp.vec3(0.0)
        return
    n = gb_geo_normal[row, col]
    npd = wp.dot(n, x)
    inv = -1.0 / x[2]
    if wp.abs(npd) < 1.0e-12:
        out_plane[row, col] = wp.vec3(inv, 0.0, 0.0)
        return
    out_plane[row, col] = wp.vec3(inv, n[0] * p.tan_x * 2.0 / float(p.width) / npd,
                                  -n[1] * p.tan_y * 2.0 / float(p.height) / npd)


@wp.func(inline=True)
def sample_occluded(p: OcclusionParams, planes: wp.array2d(dtype=wp.vec3), x: wp.vec3, s: wp.vec3) -> bool:
    """Paper step 2: project the sample point s to the screen and compare with the G-buffer there.
    Occluded when the G-buffer surface is closer to the camera than s (by more than the bias) and,
    with the range check, is at most R closer to the camera than the shaded point x (a depth range
    check: a 3D distance check |g - x| < R would wrongly drop walls whose visible point along the
    sample's line of sight is farther than R, while the ray from x to s crosses them within R).

    The G-buffer depth is read at the sample's exact sub-pixel position from the pixel's depth plane
    (``fit_depth_planes``) instead of at the pixel centre: on a surface seen at a grazing angle the
    half-pixel offset would otherwise put the surface in front of samples just above it."""
    ds = -s[2]
    if ds <= 0.0:
        return False  # behind the camera: no screen information
    inv_ds = 1.0 / ds  # the loop's one division: the depth tests below compare inverse depths
    fc = p.half_width + s[0] * inv_ds * p.sx
    fr = p.half_height - s[1] * inv_ds * p.sy
    if not (fc >= 0.0 and fr >= 0.0 and fc < p.fwidth and fr < p.fheight):
        return False  # off screen (or not a number): no information, counted open
    ic = int(fc)
    ir = int(fr)
    pl = planes[ir, ic]
    if pl[0] <= 0.0:
        return False  # background
    inv = pl[0] + pl[1] * (fc - float(ic) - 0.5) + pl[2] * (fr - float(ir) - 0.5)
    if inv <= 0.0:
        inv = pl[0]
    # occluded iff depth_g = 1/inv < ds - bias, i.e. inv * (ds - bias) > 1 (inv > 0)
    if inv * (ds - p.bias) <= 1.0:
        return False
    if p.range_check != 0:
        # drop occluders more than R in front of x: depth_g < depth_x - R, i.e. inv * (depth_x - R) > 1
        if inv * (-x[2] - p.radius) > 1.0:
            return False
    return True


def depth_planes(gbuffer: GBuffer, params: OcclusionParams) -> wp.array:
    """(height, width) vec3 inverse-depth planes of the visible triangles; 0 on empty pixels."""
    from ..parallel import ensure_loaded, launch_rows

    ensure_loaded(__name__, gbuffer.device)
    out = wp.empty(gbuffer.shape, dtype=wp.vec3, device=gbuffer.device)
    launch_rows(fit_depth_planes, gbuffer.shape, [params, gbuffer.position, gbuffer.geo_normal, out], gbuffer.device)
    return out

K0_INV = wp.constant(1.0 / (0.5 * math.sqrt(1.0 / math.pi)))  # 1 / Y0: ao = shT_0 / Y0
