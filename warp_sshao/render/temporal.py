"""Temporal accumulation: each frame's filtered occlusion blended with the reprojected history.

Per covered pixel, after the 4x4 blur (``pipeline.render`` with a ``History``):

1. Reprojection. ``raster.reproject`` gives the pixel's surface point and normal in the previous
   frame (previous camera, previous pose of its rigidly animated mesh) and its position there
   (``motion``). The previous frame's output is fetched there bilinearly.
2. Disocclusion. A bilinear tap counts only where the previous frame saw the same surface: the
   expected point lies within ``PLANE_TOLERANCE`` x its depth of the tap's tangent plane, and the
   tap's normal is within ``NORMAL_COS`` of the expected one. Taps that fail drop out of the
   bilinear weights; below ``MIN_WEIGHT`` of them left, the history is rejected (the pixel restarts).
3. Rotation. SH vectors are camera-space: the history (shT) is rotated from the previous camera's
   frame into this one's (``sh.rotation_matrix``). Scalars (ao, irradiance, radiance) are not.
4. Clamping. Each channel of the history is clamped to the min/max of the current filtered values
   over the 4x4 window of the blur (columns and rows -2..+1, covered pixels only): history that
   disagrees with what this frame sees (a moving contact shadow, a surface that changed) is pulled
   into this frame's range instead of ghosting.
5. Blend. out = h + (current - h) / n with n = min(count + 1, length): a plain mean over the first
   frames, an exponential average with weight 1 / length after that. The count is kept per pixel
   (bilinearly reprojected), 1 where the history was rejected.

The blend works on whatever per-pixel outputs the method produced, after filtering: shT (ao follows
from it), else ao, plus SSDO's radiance, or the fused SSSHO frame's (irradiance, ao). A method added
later gets it without change. shV and the bent normal stay the current frame's.

So that history adds directions instead of repeating them, frame k draws its 4x4 pattern (and the
horizon methods their slices) from seed + (k mod PATTERN_CYCLE) (``History.frame_settings``): every
frame's 16 sets are new, each stratified as the seeded one.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .. import sh
from ..errors import InputError
from ..runtime import buffers
from ..runtime.parallel import ensure_loaded, launch_rows
from ..scene.camera import Camera
from ..settings import DEFAULT_HISTORY, MAX_HISTORY
from ..sh import vec16
from .raster import GBuffer, reproject

wp.set_module_options({"enable_backward": False})

# Disocclusion thresholds. Plane distance as a fraction of the point's depth: 0 on any plane the
# tap lies on (a floor at a grazing angle too), a tessellated sphere's neighbouring facet stays far
# below it, a surface in front of or behind the point far above it.
PLANE_TOLERANCE = 0.01
NORMAL_COS = 0.9  # normals within ~26 degrees
MIN_WEIGHT = 0.25  # bilinear weight of the accepted taps below which the history is rejected
PATTERN_CYCLE = 64  # per-frame pattern seeds seed + (k mod this)


@wp.struct
class BlendParams:
    width: int
    height: int
    channels: int  # channels blended; the buffer's others are written 0 (SH entries past bands^2)
    length: float  # the history length: the largest n of the 1/n weight
    plane_tol: float
    normal_cos: float
    min_weight: float


@wp.func
def accepted(hist_position: wp.array2d(dtype=wp.vec3), hist_normal: wp.array2d(dtype=wp.vec3), p: BlendParams,
             row: int, col: int, xe: wp.vec3, ne: wp.vec3) -> float:
    """1 where tap (row, col) of the previous frame holds the surface the expected point xe (normal
    ne, previous camera space) lies on, else 0."""
    if row < 0 or row >= p.height or col < 0 or col >= p.width:
        return 0.0
    xp = hist_position[row, col]
    if xp[2] >= 0.0:
        return 0.0
    n = hist_normal[row, col]
    if wp.abs(wp.dot(n, xe - xp)) > p.plane_tol * (-xe[2]) or wp.dot(n, ne) < p.normal_cos:
        return 0.0
    return 1.0


@wp.kernel
def blend_history(row0: int, p: BlendParams, cur: wp.array3d(dtype=float), hist: wp.array3d(dtype=float),
                  hist_count: wp.array2d(dtype=float), hist_position: wp.array2d(dtype=wp.vec3),
                  hist_normal: wp.array2d(dtype=wp.vec3), gb_position: wp.array2d(dtype=wp.vec3),
                  motion: wp.array2d(dtype=wp.vec2), prev_position: wp.array2d(dtype=wp.vec3),
                  prev_normal: wp.array2d(dtype=wp.vec3), rot: wp.array2d(dtype=float),
                  out: wp.array3d(dtype=float), out_count: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    c = cur.shape[2]
    nc = p.channels
    if gb_position[row, col][2] >= 0.0:  # background
        for k in range(c):
            out[row, col, k] = cur[row, col, k]
        out_count[row, col] = 0.0
        return
    # the current neighbourhood's range: the blur's 4x4 window, covered pixels only
    lo = vec16()
    hi = vec16()
    for k in range(nc):
        lo[k] = cur[row, col, k]
        hi[k] = lo[k]
    for dj in range(-2, 2):
        for di in range(-2, 2):
            j = row + dj
            i = col + di
            if j >= 0 and j < p.height and i >= 0 and i < p.width:
                if gb_position[j, i][2] < 0.0:
                    for k in range(nc):
                        v = cur[j, i, k]
                        lo[k] = wp.min(lo[k], v)
                        hi[k] = wp.max(hi[k], v)
    # bilinear fetch at the reprojected position, disoccluded taps left out
    xe = prev_position[row, col]
    ne = prev_normal[row, col]
    m = motion[row, col]
    qx = float(col) + m[0]  # tap i's centre is at i + 0.5: the taps around the point (col + 0.5 + m)
    qy = float(row) + m[1]
    x0 = int(wp.floor(qx))
    y0 = int(wp.floor(qy))
    fx = qx - float(x0)
    fy = qy - float(y0)
    h = vec16()
    wsum = float(0.0)
    csum = float(0.0)
    if xe[2] < 0.0:
        for t in range(4):
            tx = x0 + t % 2
            ty = y0 + t // 2
            wt = wp.where(t % 2 == 1, fx, 1.0 - fx) * wp.where(t // 2 == 1, fy, 1.0 - fy)
            wt = wt * accepted(hist_position, hist_normal, p, ty, tx, xe, ne)
            if wt > 0.0:
                for k in range(nc):
                    h[k] = h[k] + wt * hist[ty, tx, k]
                csum += wt * hist_count[ty, tx]
                wsum += wt
    n = float(1.0)
    if wsum >= p.min_weight:
        inv = 1.0 / wsum
        n = wp.min(csum * inv + 1.0, p.length)
        a = 1.0 / n
        for k in range(nc):  # rotated into this frame (identity but for SH vectors), clamped, blended
            v = float(0.0)
            for j in range(nc):
                v += rot[k, j] * h[j]
            v = wp.clamp(v * inv, lo[k], hi[k])
            out[row, col, k] = v + (cur[row, col, k] - v) * a
    else:
        for k in range(nc):
            out[row, col, k] = cur[row, col, k]
    for k in range(nc, c):
        out[row, col, k] = 0.0
    out_count[row, col] = n


def _float_view(a: wp.array) -> wp.array:
    return a.reshape((*a.shape, 1)) if a.dtype == wp.float32 else a.view(float)


# the per-pixel outputs that are blended, and whether they hold SH vectors
BLENDED = (("lit", False), ("shT", True), ("ao", False), ("radiance", False))


_GROUPS: dict = {}


def motion_vectors(g: GBuffer, scene, t: float, camera: Camera, t_prev: float, prev_camera: Camera) -> GBuffer:
    """``raster.reproject`` of `g` (`scene` at time t seen by `camera`) to the frame at time t_prev
    seen by `prev_camera`: sets g.motion, g.prev_position and g.prev_normal."""
    key = (id(scene), scene.n_triangles, str(g.device))
    if key not in _GROUPS or _GROUPS[key][0] is not scene:
        _GROUPS[key] = (scene, wp.array(scene.face_groups(), dtype=wp.int32, device=g.device))
    to_prev = scene.motion_to(t, t_prev, camera.view_matrix(), prev_camera.view_matrix())
    return reproject(g, _GROUPS[key][1], to_prev, prev_camera)


class History:
    """The state carried from frame to frame by ``pipeline.render(..., history=)``: the previous
    frame's time and camera (for the motion vectors), its G-buffer points and normals, its blended
    outputs and their per-pixel frame counts. `length`: the history length N of the 1/N weight,
    1..MAX_HISTORY (1: every frame alone, but each with its own pattern)."""

    def __init__(self, length: int = DEFAULT_HISTORY):
        if isinstance(length, bool) or not isinstance(length, int) or not 1 <= length <= MAX_HISTORY:
            raise InputError(f"--history: expected a whole number of frames in [1, {MAX_HISTORY}], got {length!r}")
        self.length = length
        self.frame = 0  # frames accumulated so far
        self._pose: tuple[float, Camera] | None = None
        self._state: dict | None = None

    def prime(self, t: float, camera: Camera) -> None:
        """Set the previous frame's time and camera without any history (the frame before the first
        of an orbit): the first frame then gets motion vectors too."""
        self._pose = (t, camera)

    def frame_settings(self, settings):
        """`settings` for this frame's occlusion: the pattern seed moved on by the frame index."""
        return settings.with_(seed=(settings.seed + self.frame % PATTERN_CYCLE) % (2 ** 31))

    def accumulate(self, occ, g: GBuffer, scene, t: float, camera: Camera) -> None:
        """Blend `occ`'s filtered outputs (``occlusion.OcclusionResult``, replaced in place) with the
        history, set `g`'s motion vectors (`scene` at time t seen by `camera`), and keep this frame
        as the next one's history."""
        device = g.device
        if self._pose is not None and (self._pose[1].height, self._pose[1].width) == g.shape:
            motion_vectors(g, scene, t, camera, *self._pose)
        prev = self._state if g.motion is not None else None
        if prev is not None:
            rel = camera.view_rotation() @ np.asarray(prev["camera"].view_rotation()).T
        names = [name for name, _ in BLENDED if getattr(occ, name) is not None
                 and not (name == "ao" and (occ.shT is not None or occ.lit is not None))]
        state = {"camera": camera, "position": g.position, "normal": g.sh_normal}
        count = None
        for name in names:
            cur = getattr(occ, name)
            is_sh = dict(BLENDED)[name]
            if prev is None or name not in prev or prev[name].shape != cur.shape or prev[name].dtype != cur.dtype:
                state[name] = cur
                continue
            channels = occ.bands * occ.bands if is_sh else _float_view(cur).shape[2]
            rot = np.eye(channels)
            if is_sh:
                rot = sh.rotation_matrix(rel, occ.bands)
            p = BlendParams()
            p.height, p.width = g.shape
            p.channels = channels
            p.length = float(self.length)
            p.plane_tol, p.normal_cos, p.min_weight = PLANE_TOLERANCE, NORMAL_COS, MIN_WEIGHT
            out = buffers.empty(cur.shape, cur.dtype, device)
            count = buffers.empty(g.shape, float, device)
            ensure_loaded(__name__, device)
            launch_rows(blend_history, g.shape,
                        [p, _float_view(cur), _float_view(prev[name]), prev["count"], prev["position"],
                         prev["normal"], g.position, g.motion, g.prev_position, g.prev_normal,
                         wp.array(np.ascontiguousarray(rot, np.float32), dtype=float, device=device),
                         _float_view(out), count], device)
            setattr(occ, name, out)
            state[name] = out
        if count is None:  # no history blended: every covered pixel starts its count
            count = buffers.empty(g.shape, float, device)
            wp.copy(count, g.coverage)
        state["count"] = count
        self._state = state
        self._pose = (t, camera)
        self.frame += 1
