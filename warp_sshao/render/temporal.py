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
   into this frame's range instead of ghosting. Not where nothing moved since the previous frame
   (camera and every mesh where they were: ``History.accumulate``): there the history is exact, and
   a frame whose pattern reads a region too dark or too bright would pull it into its own error
   (`dynamic`, still camera, 64 frames: ao RMSE 0.0198 with the clamp, 0.0160 without, one frame at
   16x the slices 0.0157; widening the clamp by a quarter of the window's range instead gives
   0.0169 but the orbit's 0.0234 -> 0.0246).
5. Blend. out = h + (current - h) / n with n = min(count + 1, length): a plain mean over the first
   frames, an exponential average with weight 1 / length after that. The count is kept per pixel
   (bilinearly reprojected), 1 where the history was rejected.

The blend works on whatever per-pixel outputs the method produced, after filtering: shT (ao follows
from it), else ao, plus SSDO's radiance, or the fused SSSHO frame's (irradiance, ao). A method added
later gets it without change. shV and the bent normal stay the current frame's.

So that history adds directions instead of repeating them, frame k draws its 4x4 pattern (and the
horizon methods their slices) from seed + (k mod PATTERN_CYCLE) (``History.frame_settings``): every
frame's 16 sets are new, each stratified as the seeded one.

Cost: the five steps and the shading run as one kernel (``_make_blend``, pixel lanes on CPU). At
1280x720 (``bench``, AVX2, 2 threads) the fused SSSHO frame with accumulation takes 1.42-1.62x the
frame without (points), 1.31x with the default bitmask; most of it the blend's gathers
(docs/performance.md).
"""

import functools

import numpy as np
import warp as wp

from .. import sh
from ..errors import InputError
from ..runtime import buffers
from ..runtime.parallel import SIMD_OPTIONS, lane_module, launch_rows, pixel_lanes
from ..scene.camera import Camera
from ..settings import DEFAULT_HISTORY, MAX_HISTORY
from .raster import GBuffer, RasterParams, motion_of, raster_params, reproject
from .shading import shade_fused

wp.set_module_options({"enable_backward": False})

# Disocclusion thresholds. Plane distance as a fraction of the point's depth: 0 on any plane the
# tap lies on (a floor at a grazing angle too), a curved surface's neighbouring pixel below it (a
# pixel's footprint d off the tangent plane of a radius r by d^2 / 2r), a surface in front of or
# behind the point far above it. Orbits (24 frames, 160x120, sshao defaults, ao RMSE frames 8-23) at
# 0.01 and 26 degrees / these: dynamic 0.0241 / 0.0234, spheres 0.0348 / 0.0321, bunny 0.0275 /
# 0.0266, figure1 0.0588 / 0.0581, thin 0.0363 / 0.0365 (planes alone: no change); `dynamic`'s
# ghosting 1.18x / 1.11x, its still view unchanged (the reprojection is exact there).
PLANE_TOLERANCE = 0.002
NORMAL_COS = 0.98  # normals within ~11.5 degrees
MIN_WEIGHT = 0.25  # bilinear weight of the accepted taps below which the history is rejected
PATTERN_CYCLE = 64  # per-frame pattern seeds seed + (k mod this)


@wp.struct
class BlendParams:
    width: int
    height: int
    length: float  # the history length: the largest n of the 1/n weight
    plane_tol: float
    normal_cos: float
    min_weight: float
    clamp: int  # 1: clamp the history to the current window's range; 0: nothing moved since its frame


@wp.func(inline=True)
def accepted(p: BlendParams, row: int, col: int, xp: wp.vec3, n: wp.vec3, xe: wp.vec3, ne: wp.vec3) -> float:
    """1 where tap (row, col) of the previous frame, its point xp and normal n, holds the surface the
    expected point xe (normal ne, previous camera space) lies on, else 0 (also outside the image)."""
    inside = row >= 0 and row < p.height and col >= 0 and col < p.width
    off = wp.abs(wp.dot(n, xe - xp)) > p.plane_tol * (-xe[2]) or wp.dot(n, ne) < p.normal_cos
    return wp.where(inside and xp[2] < 0.0 and not off, 1.0, 0.0)


# The blend across pixel lanes (occlusion.common: "pixel lanes"): on CPU a thread blends `lanes`
# consecutive pixels of a row, so that the lane loops run in SIMD registers; on CUDA `lanes` is 1.
# Every branch is a select, and the buffers the SIMD loops read are float views (a load or select
# of a whole vector keeps a loop scalar); the loops that are scalar anyway (the G-buffer, the taps,
# the stores) read and write whole vectors, one address each (blend stage, 1280x720, 2 threads,
# AVX2: 36.9 -> 34.2 ms). The 4x4 window's range is taken separably: the extremes of each of the
# lanes + 3 columns the lanes' windows span (over their 4 rows), then per lane those of 4
# neighbouring columns. The options leave out -ffp-contract=fast: every lane count gives the same
# bits.
BLEND_OPTIONS = {"enable_backward": False, "cpu_compiler_flags": SIMD_OPTIONS["cpu_compiler_flags"].replace(
    " -ffp-contract=fast", "")}


def _make_blend(lanes: int, width: int, channels: int, rotate: bool, shade: bool = False) -> wp.Kernel:
    """The blend of a buffer of `width` floats per pixel whose first `channels` are blended (the rest
    are written 0: SH entries past bands^2), rotated between the cameras' frames when `rotate` (SH).
    The reprojection (``raster.reproject``'s) runs in the same kernel, which writes the motion vectors.
    `shade`: the buffer is the fused SSSHO frame's (irradiance, ao), also shaded as
    ``shading.shade_fused`` does it (out_rgb, out_ao): one pass less."""
    span = lanes + 3  # the columns of the lanes' windows
    Chan = wp.types.vector(length=width, dtype=wp.float32)  # a pixel of the blended buffer
    Rot = wp.types.matrix(shape=(channels, channels), dtype=wp.float32)
    Span = wp.types.matrix(shape=(channels, span), dtype=wp.float32)
    Acc = wp.types.matrix(shape=(channels, lanes), dtype=wp.float32)
    Lanes = wp.types.vector(length=lanes, dtype=wp.float32)
    Pair = wp.types.matrix(shape=(2, lanes), dtype=wp.float32)
    Shaded = wp.types.matrix(shape=(4, lanes), dtype=wp.float32)  # rgb, ao
    # per lane: its point (0..2), normal (3..5) and its mesh's map to the previous camera space (rows
    # 0..2 of the 4x4, 6..17)
    Pixel = wp.types.matrix(shape=(18, lanes), dtype=wp.float32)
    Tris = wp.types.vector(length=lanes, dtype=wp.int32)
    # per lane: where its point was (xe 0..2, ne 3..5) and the bilinear weights' fractions (6, 7)
    Reproj = wp.types.matrix(shape=(8, lanes), dtype=wp.float32)
    # per lane and tap t (rows t * tap ...): the previous frame's point (0..2), normal (3..5), count (6)
    # and the blended channels there
    tap = 7 + channels
    Taps = wp.types.matrix(shape=(4 * tap, lanes), dtype=wp.float32)

    def blend_history(row0: int, p: BlendParams, prev: RasterParams, cur: wp.array3d(dtype=float),
                      hist: wp.array2d(dtype=Chan), hist_count: wp.array2d(dtype=float),
                      hist_position: wp.array2d(dtype=wp.vec3), hist_normal: wp.array2d(dtype=wp.vec3),
                      gb_position: wp.array2d(dtype=wp.vec3), gb_normal: wp.array2d(dtype=wp.vec3),
                      gb_prim: wp.array2d(dtype=wp.int32), face_group: wp.array(dtype=wp.int32),
                      to_prev: wp.array3d(dtype=float), rot: Rot, face_albedo: wp.array2d(dtype=float),
                      out: wp.array2d(dtype=Chan), out_count: wp.array2d(dtype=float),
                      out_motion: wp.array2d(dtype=wp.vec2), out_rgb: wp.array2d(dtype=wp.vec3),
                      out_ao: wp.array2d(dtype=float)):
        r, group = wp.tid()
        row = row0 + r
        c0 = group * wp.static(lanes)
        # the current neighbourhood's range, the blur's 4x4 window (columns and rows -2..+1, clamped
        # to the image), covered pixels only: first each column's over the window's rows
        clo = Span()
        chi = Span()
        j = int(0)
        while j < wp.static(span):
            i = wp.clamp(c0 - 2 + j, 0, p.width - 1)
            for k in range(wp.static(channels)):
                clo[k, j] = wp.inf
                chi[k, j] = -wp.inf
            for dj in range(wp.static(-2), wp.static(2)):
                y = wp.clamp(row + dj, 0, p.height - 1)
                seen = gb_prim[y, i] >= 0
                for k in range(wp.static(channels)):
                    v = cur[y, i, k]
                    # an uncovered pixel enters as +-inf (a select of the running extreme became branches)
                    clo[k, j] = wp.min(clo[k, j], wp.where(seen, v, wp.inf))
                    chi[k, j] = wp.max(chi[k, j], wp.where(seen, v, -wp.inf))
            j += 1
        # the lanes' G-buffer and maps first, in loops of their own (their data-dependent reads keep a
        # loop scalar), so that the blend below reads them in SIMD lanes; a group on one mesh reads
        # its map once
        px = Pixel()
        tris = Tris()
        g0 = face_group[wp.max(gb_prim[row, wp.min(c0, p.width - 1)], 0)]
        one_mesh = bool(True)
        j = int(0)
        while j < wp.static(lanes):
            col = wp.min(c0 + j, p.width - 1)
            tris[j] = gb_prim[row, col]
            one_mesh = one_mesh and face_group[wp.max(tris[j], 0)] == g0
            xg = gb_position[row, col]
            ng = gb_normal[row, col]
            for e in range(3):
                px[e, j] = xg[e]
                px[3 + e, j] = ng[e]
            j += 1
        if one_mesh:
            for e in range(12):
                v = to_prev[g0, e // 4, e % 4]
                j = int(0)
                while j < wp.static(lanes):
                    px[6 + e, j] = v
                    j += 1
        else:
            j = int(0)
            while j < wp.static(lanes):
                g = face_group[wp.max(tris[j], 0)]
                for e in range(12):
                    px[6 + e, j] = to_prev[g, e // 4, e % 4]
                j += 1
        h = Acc()
        res = Acc()
        count = Lanes()
        motion = Pair()
        shaded = Shaded()
        rp = Reproj()
        x0s = Tris()
        y0s = Tris()
        j = int(0)
        while j < wp.static(lanes):
            col = wp.min(c0 + j, p.width - 1)
            covered = tris[j] >= 0
            # the point and its normal in the previous frame, and where it was seen there
            m = wp.mat44(px[6, j], px[7, j], px[8, j], px[9, j], px[10, j], px[11, j], px[12, j], px[13, j],
                         px[14, j], px[15, j], px[16, j], px[17, j], 0.0, 0.0, 0.0, 1.0)
            xe = wp.transform_point(m, wp.vec3(px[0, j], px[1, j], px[2, j]))
            ne = wp.transform_vector(m, wp.vec3(px[3, j], px[4, j], px[5, j]))
            mv = motion_of(prev, xe, row, col)
            motion[0, j] = wp.where(covered, mv[0], 0.0)
            motion[1, j] = wp.where(covered, mv[1], 0.0)
            # bilinear fetch at the reprojected position, disoccluded taps left out
            qx = float(col) + mv[0]  # tap i's centre is at i + 0.5: the taps around col + 0.5 + motion
            qy = float(row) + mv[1]
            x0s[j] = int(wp.floor(qx))
            y0s[j] = int(wp.floor(qy))
            rp[6, j] = qx - float(x0s[j])
            rp[7, j] = qy - float(y0s[j])
            for e in range(3):
                rp[e, j] = xe[e]
                rp[3 + e, j] = ne[e]
            j += 1
        # the taps' history, in a loop of its own (data-dependent reads keep a loop scalar)
        taps = Taps()
        j = int(0)
        while j < wp.static(lanes):
            for t in range(4):
                ty = wp.clamp(y0s[j] + t // 2, 0, p.height - 1)
                tx = wp.clamp(x0s[j] + t % 2, 0, p.width - 1)
                xp = hist_position[ty, tx]
                nt = hist_normal[ty, tx]
                hv = hist[ty, tx]
                for e in range(3):
                    taps[t * tap + e, j] = xp[e]
                    taps[t * tap + 3 + e, j] = nt[e]
                taps[t * tap + 6, j] = hist_count[ty, tx]
                for k in range(wp.static(channels)):
                    taps[t * tap + 7 + k, j] = hv[k]
            j += 1
        j = int(0)
        while j < wp.static(lanes):
            col = wp.min(c0 + j, p.width - 1)
            tri = tris[j]
            covered = tri >= 0
            xe = wp.vec3(rp[0, j], rp[1, j], rp[2, j])
            ne = wp.vec3(rp[3, j], rp[4, j], rp[5, j])
            fx = rp[6, j]
            fy = rp[7, j]
            wsum = float(0.0)
            csum = float(0.0)
            for t in range(4):
                tx = x0s[j] + t % 2
                ty = y0s[j] + t // 2
                o = t * tap
                wt = wp.where(t % 2 == 1, fx, 1.0 - fx) * wp.where(t // 2 == 1, fy, 1.0 - fy)
                xp = wp.vec3(taps[o, j], taps[o + 1, j], taps[o + 2, j])
                nt = wp.vec3(taps[o + 3, j], taps[o + 4, j], taps[o + 5, j])
                wt = wt * wp.where(xe[2] < 0.0, accepted(p, ty, tx, xp, nt, xe, ne), 0.0)
                use = wt > 0.0
                for k in range(wp.static(channels)):
                    h[k, j] = h[k, j] + wp.where(use, wt * taps[o + 7 + k, j], 0.0)
                csum += wp.where(use, wt * taps[o + 6, j], 0.0)
                wsum += wp.where(use, wt, 0.0)
            keep = covered and wsum >= p.min_weight
            inv = 1.0 / wsum
            for k in range(wp.static(channels)):
                h[k, j] = h[k, j] * inv
            n = wp.min(csum * inv + 1.0, p.length)
            a = 1.0 / n
            for k in range(wp.static(channels)):
                v = h[k, j]
                if wp.static(rotate):  # rot * h, in the order of Warp's matrix-vector product
                    v = rot[k, 0] * h[0, j]
                    for c in range(1, wp.static(channels)):
                        v = v + rot[k, c] * h[c, j]
                lo = wp.min(wp.min(wp.min(clo[k, j], clo[k, j + 1]), clo[k, j + 2]), clo[k, j + 3])
                hi = wp.max(wp.max(wp.max(chi[k, j], chi[k, j + 1]), chi[k, j + 2]), chi[k, j + 3])
                v = wp.where(p.clamp != 0, wp.clamp(v, lo, hi), v)
                now = cur[row, col, k]
                res[k, j] = wp.where(keep, v + (now - v) * a, now)
            count[j] = wp.where(keep, n, wp.where(covered, 1.0, 0.0))
            if wp.static(shade):  # shading.exit_radiance, 0 on background
                face = wp.max(tri, 0)
                for ch in range(3):
                    shaded[ch, j] = wp.where(covered, face_albedo[face, ch] * wp.max(res[ch, j], 0.0), 0.0)
                shaded[3, j] = wp.where(covered, wp.clamp(res[3, j], 0.0, 1.0), 0.0)
            j += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < p.width:
                ov = Chan()
                for k in range(wp.static(channels)):
                    ov[k] = res[k, j]
                out[row, col] = ov
                out_count[row, col] = count[j]
                out_motion[row, col] = wp.vec2(motion[0, j], motion[1, j])
                if wp.static(shade):
                    out_rgb[row, col] = wp.vec3(shaded[0, j], shaded[1, j], shaded[2, j])
                    out_ao[row, col] = shaded[3, j]
            j += 1

    module = lane_module(__name__, lanes, BLEND_OPTIONS)
    key = f"blend_history_{lanes}_{width}_{channels}{'_sh' if rotate else ''}{'_lit' if shade else ''}"
    return wp.Kernel(blend_history, key=key, module=wp.get_module(module))


@functools.cache
def blend_kernels(lanes: int) -> dict:
    """The blend kernels for `lanes` pixel lanes, keyed (width, channels, rotate, shade), made on first use,
    every variant of a lane count at once so that its module compiles once: ao (1), radiance (3),
    the fused frame's (irradiance, ao) (4, shaded), and shT's vec16 of 1..4 bands (1, 4, 9, 16;
    rotated past band 0)."""
    return {(w, c, rot, lit): _make_blend(lanes, w, c, rot, lit) for w, c, rot, lit in (
        (1, 1, False, False), (3, 3, False, False), (4, 4, False, True), (16, 1, False, False), (16, 4, True, False),
        (16, 9, True, False), (16, 16, True, False))}


def _float_view(a: wp.array) -> wp.array:
    return a.reshape((*a.shape, 1)) if a.dtype == wp.float32 else a.view(float)


def _vector_view(a: wp.array) -> wp.array:
    """`a` with a vector of floats per pixel (a float buffer's of length 1)."""
    return a.view(wp.types.vector(length=1, dtype=wp.float32)) if a.dtype == wp.float32 else a


# the per-pixel outputs that are blended, and whether they hold SH vectors
BLENDED = (("lit", False), ("shT", True), ("ao", False), ("radiance", False))


_GROUPS: dict = {}


def _face_groups(scene, device) -> wp.array:
    """``Scene.face_groups`` on the device, kept for the last scene seen per device."""
    key = str(wp.get_device(device))
    if key not in _GROUPS or _GROUPS[key][0] is not scene:
        _GROUPS[key] = (scene, wp.array(scene.face_groups(), dtype=wp.int32, device=device))
    return _GROUPS[key][1]


def motion_vectors(g: GBuffer, scene, t: float, camera: Camera, t_prev: float, prev_camera: Camera) -> GBuffer:
    """``raster.reproject`` of `g` (`scene` at time t seen by `camera`) to the frame at time t_prev
    seen by `prev_camera`: sets g.motion, g.prev_position and g.prev_normal."""
    to_prev = scene.motion_to(t, t_prev, camera.view_matrix(), prev_camera.view_matrix())
    return reproject(g, _face_groups(scene, g.device), to_prev, prev_camera)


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
        # the previous frame: "camera", "position", "normal" (its G-buffer), "count" (frames per
        # pixel) and each blended output by name; None before the first frame
        self.state: dict | None = None

    def prime(self, t: float, camera: Camera) -> None:
        """Set the previous frame's time and camera without any history (the frame before the first
        of an orbit): the first frame then gets motion vectors too."""
        self._pose = (t, camera)

    def frame_settings(self, settings):
        """`settings` for this frame's occlusion: the pattern seed moved on by the frame index."""
        return settings.with_(seed=(settings.seed + self.frame % PATTERN_CYCLE) % (2 ** 31))

    def accumulate(self, occ, g: GBuffer, scene, t: float, camera: Camera):
        """Blend `occ`'s filtered outputs (``occlusion.OcclusionResult``, replaced in place) with the
        history, set `g`'s motion vectors (`scene` at time t seen by `camera`), and keep this frame
        as the next one's history. Returns the shaded (rgb, ao) of the fused SSSHO frame's ``lit``
        (``shading.shade_fused`` of the blend, in the same kernel), else None."""
        device = g.device
        pose = self._pose if self._pose is not None and (self._pose[1].height, self._pose[1].width) == g.shape \
            else None
        prev = self.state if pose is not None else None
        names = [name for name, _ in BLENDED if getattr(occ, name) is not None
                 and not (name == "ao" and (occ.shT is not None or occ.lit is not None))]
        names = [name for name in names if prev is not None and name in prev
                 and prev[name].shape == getattr(occ, name).shape and prev[name].dtype == getattr(occ, name).dtype]
        state = {"camera": camera, "position": g.position, "normal": g.sh_normal}
        state.update({name: getattr(occ, name) for name, _ in BLENDED if getattr(occ, name) is not None})
        count = shaded = None
        if pose is not None and not names:  # nothing to blend: the motion vectors alone
            motion_vectors(g, scene, t, camera, *pose)
        elif names:
            lanes = pixel_lanes(device)
            g.motion = buffers.empty(g.shape, wp.vec2, device)
            groups = _face_groups(scene, device)
            # the lanes read triangle 0 (and its mesh's map) for empty pixels: there must be one
            albedo = g.face_albedo if g.face_albedo.shape[0] else buffers.placeholder(1, wp.vec3, device)
            if not groups.shape[0]:
                groups = buffers.placeholder(1, wp.int32, device)
            motion = scene.motion_to(t, pose[0], camera.view_matrix(), pose[1].view_matrix())
            maps = motion.astype(np.float32)
            to_prev = wp.array(maps, dtype=float, device=device) if len(maps) else \
                buffers.placeholder((1, 4, 4), float, device)
            # nothing moved (the same camera, every mesh where it was): the history is exact there
            still = pose[1] == camera and bool(np.allclose(motion, np.eye(4), rtol=0.0, atol=1e-9))
            rel = camera.view_rotation() @ np.asarray(prev["camera"].view_rotation()).T
            p = BlendParams()
            p.height, p.width = g.shape
            p.length = float(self.length)
            p.plane_tol, p.normal_cos, p.min_weight = PLANE_TOLERANCE, NORMAL_COS, MIN_WEIGHT
            p.clamp = 0 if still else 1
            count = buffers.empty(g.shape, float, device)
        for name in names:
            cur = getattr(occ, name)
            is_sh = dict(BLENDED)[name]
            width = _vector_view(cur).dtype._length_
            channels = occ.bands * occ.bands if is_sh else width
            rotate = is_sh and occ.bands > 1
            rot = wp.types.matrix(shape=(channels, channels), dtype=wp.float32)(*np.asarray(
                sh.rotation_matrix(rel, occ.bands) if rotate else np.eye(channels), np.float32).ravel())
            out = buffers.empty(cur.shape, cur.dtype, device)
            lit = name == "lit"
            rgb = buffers.empty(g.shape if lit else (1, 1), wp.vec3, device)
            ao = buffers.empty(g.shape if lit else (1, 1), float, device)
            launch_rows(blend_kernels(lanes)[width, channels, rotate, lit], g.shape,
                        [p, raster_params(pose[1]), _float_view(cur), _vector_view(prev[name]), prev["count"],
                         prev["position"], prev["normal"], g.position, g.sh_normal, g.prim_index, groups, to_prev,
                         rot, albedo.view(float), _vector_view(out), count, g.motion, rgb, ao], device, lanes)
            if lit:
                shaded = (rgb, ao)
            setattr(occ, name, out)
            state[name] = out
        if count is None:  # no history blended: every covered pixel starts its count
            count = buffers.empty(g.shape, float, device)
            wp.copy(count, g.coverage)
            if occ.lit is not None:
                shaded = shade_fused(occ.lit, g)
        state["count"] = count
        self.state = state
        self._pose = (t, camera)
        self.frame += 1
        return shaded
