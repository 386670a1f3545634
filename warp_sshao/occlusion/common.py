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

# Depth bias of the occlusion test as a fraction of R: a sample must be this much behind the
# G-buffer surface to count, which keeps flat tessellated surfaces from occluding themselves.
DEPTH_BIAS = 0.02


@wp.struct
class OcclusionParams:
    """Derived per-frame parameters seen by the occlusion kernels."""
    width: int
    height: int
    sx: float  # pixels per unit of x/(-z)
    sy: float
    tan_x: float
    tan_y: float
    radius: float  # R, camera space == world units (the view is a rigid transform)
    radius_sq: float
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


@dataclass
class OcclusionResult:
    """Per-pixel outputs, (height, width) Warp arrays, camera space, 0 on empty pixels.

    ao        float32  ambient occlusion in [0, 1] (1 = open)
    shV, shT  vec16    SH of V and of the transfer T = V max(0, n.w)/pi; entries >= bands^2 are 0
    radiance  vec3     set by methods that shade per sample (ssdo, reference); else None
    """
    ao: wp.array
    bands: int
    shV: wp.array | None = None
    shT: wp.array | None = None
    radiance: wp.array | None = None
    timings: dict = field(default_factory=dict)


def zonal_vec4(z: np.ndarray) -> wp.vec4:
    out = np.zeros(4, np.float32)
    out[: len(z)] = z
    return wp.vec4(*out)


def derive_params(settings: Settings, frame: Frame) -> OcclusionParams:
    cam = frame.camera
    p = OcclusionParams()
    p.width, p.height = cam.width, cam.height
    p.tan_y = cam.tan_half_fov
    p.tan_x = cam.tan_half_fov * cam.aspect
    p.sx = cam.width / (2.0 * p.tan_x)
    p.sy = cam.height / (2.0 * p.tan_y)
    r = float(frame.radius)
    # An infinite radius still needs finite sample distances on screen: use the view's far plane.
    p.radius = r if math.isfinite(r) else float(cam.far)
    p.radius_sq = p.radius * p.radius if math.isfinite(r) else 3.0e38
    p.bias = DEPTH_BIAS * p.radius if math.isfinite(r) else 1e-4 * float(cam.far)
    p.range_check = int(settings.range_check and math.isfinite(r))
    p.samples = settings.samples
    p.bands = settings.bands
    p.interleave = int(settings.interleave)
    p.two_pi_over_n = 2.0 * math.pi / settings.samples
    p.open_v = zonal_vec4(hemisphere_zonal(settings.bands))
    p.open_t = zonal_vec4(clamped_cosine_zonal(settings.bands))
    return p


_PATTERN_CACHE: dict = {}


def pattern_arrays(samples: int, seed: int, device) -> tuple[wp.array, wp.array]:
    """The 4x4 interleaved pattern on the device: (16, N) vec4 (tangent direction xyz, distance
    fraction) and (16, N) float cosine weights c_i normalised per set. Cached per (N, seed, device)."""
    key = (samples, seed, str(wp.get_device(device)))
    if key not in _PATTERN_CACHE:
        pat = interleaved_pattern(samples, seed).astype(np.float32)
        cos = pat[..., 2].astype(np.float64)
        weights = (cos / cos.sum(axis=1, keepdims=True)).astype(np.float32)
        _PATTERN_CACHE[key] = (wp.array(pat, dtype=wp.vec4, device=device),
                               wp.array(weights, dtype=float, device=device))
    return _PATTERN_CACHE[key]


def light_vectors(light_sh: np.ndarray, device) -> wp.array:
    """(3,) vec16: the R, G, B lighting SH vectors (camera space), zero-padded to 16."""
    out = np.zeros((3, 16), np.float32)
    out[:, : light_sh.shape[0]] = np.asarray(light_sh, np.float32).T
    return wp.array(out, dtype=vec16, device=device)


@wp.func
def pattern_set(p: OcclusionParams, row: int, col: int) -> int:
    if p.interleave != 0:
        return (row % 4) * 4 + (col % 4)
    return 0


@wp.func
def sample_occluded(p: OcclusionParams, gb_position: wp.array2d(dtype=wp.vec3), x: wp.vec3, s: wp.vec3) -> bool:
    """Paper step 2: project the sample point s to the screen and compare with the G-buffer there.
    Occluded when the G-buffer surface is closer to the camera than s (by more than the bias) and,
    with the range check, lies within R of the shaded point x."""
    ds = -s[2]
    if ds <= 0.0:
        return False  # behind the camera: no screen information
    fc = 0.5 * float(p.width) + s[0] / ds * p.sx
    fr = 0.5 * float(p.height) - s[1] / ds * p.sy
    if fc < 0.0 or fr < 0.0 or fc >= float(p.width) or fr >= float(p.height):
        return False  # off screen: no information, counted open
    g = gb_position[int(fr), int(fc)]
    dg = -g[2]
    if dg <= 0.0:
        return False  # background
    if dg >= ds - p.bias:
        return False
    if p.range_check != 0:
        if wp.length_sq(g - x) > p.radius_sq:
            return False
    return True


K0_INV = wp.constant(1.0 / (0.5 * math.sqrt(1.0 / math.pi)))  # 1 / Y0: ao = shT_0 / Y0
