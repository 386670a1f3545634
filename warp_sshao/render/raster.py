"""BVH-free rasterizer in Warp kernels: triangles -> visibility buffer -> G-buffer (paper step 1).

Pipeline: ``upload_scene`` (once per frame) -> ``rasterize`` -> ``VisBuffer`` -> ``resolve_gbuffer``
-> ``GBuffer``. Conventions (camera, pixels, depth) are docs/conventions.md's.

Rasterization is per triangle: transform to camera space, clip against the near plane (a floor that
passes under and behind the camera stays correct), project, and walk the pixel centres of the
screen bounding box. Coverage uses edge functions evaluated in float64 in a *canonical* vertex order,
so the two triangles sharing an edge compute bit-identical (negated) values, and a half-plane tie rule
gives each pixel on a shared edge to exactly one of them: no cracks, no double coverage. Both faces are
drawn. The depth test keeps the minimum of a packed 64-bit key (depth bits << 32 | triangle id), so
ties go to the lower triangle id, deterministically.

CPU: ``wp.atomic_min`` is a plain read-modify-write there, so each thread of the pool rasterizes its
share of the triangles into a private key buffer and a merge pass takes the per-pixel minimum. CUDA:
one launch into one buffer with real atomics.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..runtime import buffers
from ..runtime.parallel import SIMD_OPTIONS, ensure_loaded, lane_module, launch_rows, pixel_lanes, run_tiles, tile_count
from ..scene.camera import Camera

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time

EMPTY_KEY = np.int64(np.iinfo(np.int64).max)
_EMPTY_KEY = wp.constant(wp.int64(EMPTY_KEY))
_TRI_MASK = wp.constant(wp.int64(0xFFFFFFFF))
# The exit layer keeps back faces at least this far behind the visible surface, as a ratio of
# inverse depths: the visible triangle itself and its coplanar neighbours never count.
EXIT_GAP = wp.constant(1.0 - 1.0e-4)


@wp.struct
class RasterParams:
    """Derived per-frame camera parameters seen by the kernels."""
    view: wp.mat44  # world -> camera
    sx: wp.float64  # pixels per unit of x/(-z)
    sy: wp.float64  # pixels per unit of y/(-z)
    width: int
    height: int
    near: float
    far: float
    tan_x: float  # tan(fov_y/2) * aspect
    tan_y: float  # tan(fov_y/2)
    pix_x: float  # a pixel's width and height on the plane z = -1: 2 tan_x / width, 2 tan_y / height
    pix_y: float


def raster_params(camera: Camera) -> RasterParams:
    p = RasterParams()
    p.view = wp.mat44(*camera.view_matrix().astype(np.float32).ravel())
    p.tan_y = camera.tan_half_fov
    p.tan_x = camera.tan_half_fov * camera.aspect
    p.sx = wp.float64(camera.width / (2.0 * p.tan_x))
    p.sy = wp.float64(camera.height / (2.0 * p.tan_y))
    p.width, p.height = camera.width, camera.height
    p.pix_x = 2.0 * p.tan_x / camera.width
    p.pix_y = 2.0 * p.tan_y / camera.height
    p.near, p.far = camera.near, camera.far
    return p


@dataclass
class DeviceScene:
    """A flattened scene on one device. Contracts:
    vertices (V,) vec3 world; faces (F,) vec3i; corner_normals (3F,) vec3 world, unit, corner c of
    face f at 3f + c; face_albedo (F,) vec3 linear RGB in [0, 1]; face_group (F,) int32 each
    triangle's mesh, or None (one mesh)."""
    vertices: wp.array
    faces: wp.array
    corner_normals: wp.array
    face_albedo: wp.array
    face_group: wp.array | None = None

    @property
    def n_triangles(self) -> int:
        return self.faces.shape[0]


def upload_scene(vertices, faces, corner_normals, face_albedo, device=None, face_group=None) -> DeviceScene:
    """Copy numpy scene arrays (as from ``Scene.flatten()``, and ``Scene.face_groups()``) to the device."""
    return DeviceScene(
        face_group=None if face_group is None else wp.array(np.ascontiguousarray(face_group, np.int32), dtype=wp.int32,
                                                            device=device),
        vertices=wp.array(np.ascontiguousarray(vertices, np.float32), dtype=wp.vec3, device=device),
        faces=wp.array(np.ascontiguousarray(faces, np.int32), dtype=wp.vec3i, device=device),
        corner_normals=wp.array(np.ascontiguousarray(corner_normals, np.float32).reshape(-1, 3), dtype=wp.vec3,
                                device=device),
        face_albedo=wp.array(np.ascontiguousarray(face_albedo, np.float32), dtype=wp.vec3, device=device),
    )


def upload(scene, t: float = 0.0, device=None) -> DeviceScene:
    """``upload_scene`` of a ``scene.Scene`` at time t, with its meshes' triangle groups."""
    return upload_scene(*scene.flatten(t), device=device, face_group=scene.face_groups())


@dataclass
class VisBuffer:
    """keys: (workers, height, width) int64, one private depth buffer per raster worker, each entry
    (float bits of depth << 32) | triangle id, EMPTY_KEY where empty. A pixel's visible triangle is
    the minimum over the workers (``key``); ``resolve_gbuffer`` takes it on the fly."""
    keys: wp.array
    camera: Camera
    vertices: wp.array  # (V,) vec3 the scene's vertices in camera space (``camera_vertices``)

    @property
    def key(self) -> wp.array:
        """(height, width) int64: the merged visibility, EMPTY_KEY where empty."""
        out = wp.empty(self.keys.shape[1:], dtype=wp.int64, device=self.keys.device)
        wp.launch(merge_keys, dim=out.shape, inputs=[self.keys, out], device=self.keys.device)
        return out


@dataclass
class GBuffer:
    """Per-pixel surface attributes, all (height, width) Warp arrays on one device, camera space.

    position   vec3     exact point on the visible triangle (ray through the pixel centre); 0 if empty
    sh_normal  vec3     unit interpolated shading normal, on the geometric normal's side; 0 if empty
    geo_normal vec3     unit geometric normal facing the camera; 0 if empty
    depth      float32  -position.z (> 0); 0 if empty
    albedo     vec3     linear RGB; 0 if empty
    prim_index int32    triangle index into the flattened scene; -1 if empty
    coverage   float32  1 where a triangle covers the pixel centre, else 0
    plane      float32  (height * width, 3), row-major pixels: the visible triangle's inverse depth
                        as an affine function of the screen position, (1/depth at the pixel centre,
                        d/dcol, d/drow); 0 if empty. The occlusion test reads it at sub-pixel
                        positions; a flat float table so that SIMD sample loops can gather from it.
    exit       float32  (height * width, 4), row-major pixels: ``plane``'s three columns, then the
                        depth where the pixel ray leaves the closed surface it sees (``exit_layer``),
                        0 if unknown; made on first use. One row per bitmask (and gtao) sample: a
                        single address and cache line for both (1280x720 bitmask kernel 0.87x the
                        time of the two tables)
    face_albedo vec3    (F,) the scene's per-triangle albedo, which prim_index points into
    face_group int32    (F,) each triangle's mesh (DeviceScene.face_group), or None
    vertices, faces     the frame's camera-space vertices and the scene's faces

    Set by ``reproject`` (the previous frame's camera and rigid mesh poses), else None:
    motion        vec2  this pixel's position in the previous frame minus its centre, in pixels
                        (+x right, +y down; docs/conventions.md's ``motion.X/.Y``); 0 if empty or if
                        the point was behind the previous camera
    prev_position vec3  the pixel's surface point in the previous frame's camera space (its mesh in
                        the previous pose); 0 if empty
    prev_normal   vec3  its shading normal there (carried by the same rigid motion); 0 if empty

    geo_normal, depth, albedo and coverage follow from the others; they are made on first use (a
    frame that only shades reads the albedo through prim_index and never writes them).
    """
    position: wp.array
    sh_normal: wp.array
    prim_index: wp.array
    plane: wp.array
    face_albedo: wp.array
    vertices: wp.array
    faces: wp.array
    camera: Camera
    face_group: wp.array | None = field(default=None, repr=False, compare=False)
    motion: wp.array | None = field(default=None, repr=False, compare=False)
    prev_position: wp.array | None = field(default=None, repr=False, compare=False)
    prev_normal: wp.array | None = field(default=None, repr=False, compare=False)
    _derived: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _exit: wp.array | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.position.shape

    @property
    def device(self):
        return self.position.device

    @property
    def geo_normal(self) -> wp.array:
        return self._derive()[0]

    @property
    def depth(self) -> wp.array:
        return self._derive()[1]

    @property
    def albedo(self) -> wp.array:
        return self._derive()[2]

    @property
    def coverage(self) -> wp.array:
        return self._derive()[3]

    @property
    def exit(self) -> wp.array:
        """``exit_layer``'s (H * W, 4) planes and exit depths, made on first use (the bitmask and gtao read
        them)."""
        if self._exit is None:
            self._exit = exit_layer(self)
        return self._exit

    def _derive(self) -> tuple[wp.array, wp.array, wp.array, wp.array]:
        if self._derived is None:
            device = self.device
            ensure_loaded(__name__, device)
            out = (buffers.empty(self.shape, wp.vec3, device), buffers.empty(self.shape, float, device),
                   buffers.empty(self.shape, wp.vec3, device), buffers.empty(self.shape, float, device))
            launch_rows(derive_attributes, self.shape, [self.position, self.prim_index, self.vertices, self.faces,
                                                        self.face_albedo, *out], device)
            self._derived = out
        return self._derived

    def numpy(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).numpy() for k in
                ("position", "sh_normal", "geo_normal", "depth", "albedo", "prim_index", "coverage")}


# ------------------------------------------------------------------------------------------------
# Warp functions


@wp.func_native("""
union { float f; int32_t i; } u;
u.f = x;
return u.i;
""")
def float_bits(x: float) -> wp.int32: ...


@wp.func_native("""
union { float f; int32_t i; } u;
u.i = x;
return u.f;
""")
def bits_float(x: wp.int32) -> float: ...


@wp.func(inline=True)
def to_camera(view: wp.mat44, p: wp.vec3) -> wp.vec3:
    return wp.transform_point(view, p)


@wp.func(inline=True)
def clip_edge(a: wp.vec3, b: wp.vec3, da: float, db: float) -> wp.vec3:
    # Always interpolate from the inside vertex a to the outside vertex b, so both triangles that
    # share a clipped edge create the bit-identical vertex.
    t = da / (da - db)
    return a + t * (b - a)


@wp.func(inline=True)
def edge_origin_first(ax: wp.float64, ay: wp.float64, bx: wp.float64, by: wp.float64) -> bool:
    return ax < bx or (ax == bx and ay < by)


@wp.func(inline=True)
def edge_eval(ax: wp.float64, ay: wp.float64, bx: wp.float64, by: wp.float64, px: wp.float64, py: wp.float64) -> wp.float64:
    """Edge function E(a, b; p) = (b - a) x (p - a), computed from the canonically first vertex so
    that E(a, b; p) == -E(b, a; p) exactly."""
    if edge_origin_first(ax, ay, bx, by):
        return (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    return -((ax - bx) * (py - by) - (ay - by) * (px - bx))


@wp.func(inline=True)
def edge_owns(dx: wp.float64, dy: wp.float64) -> bool:
    # Tie rule for pixels exactly on an edge: an edge traversed in direction (dx, dy) owns them iff the
    # direction lies in a fixed half-plane; the neighbour traverses it the other way and does not.
    return dy < wp.float64(0.0) or (dy == wp.float64(0.0) and dx > wp.float64(0.0))


@wp.func(inline=True)
def edge_inside(w: wp.float64, dx: wp.float64, dy: wp.float64) -> bool:
    return w > wp.float64(0.0) or (w == wp.float64(0.0) and edge_owns(dx, dy))


@wp.func(inline=True)
def raster_triangle(p: RasterParams, a: wp.vec3, b: wp.vec3, c: wp.vec3, tri: int,
                    out_key: wp.array2d(dtype=wp.int64), behind: wp.array2d(dtype=float)):
    """Rasterize one camera-space triangle that lies in front of the near plane. `behind` (the exit
    layer's pass; (1, 3) in the visibility pass): the G-buffer's depth planes, and only pixels where
    the triangle lies behind the visible surface take it."""
    za = wp.float64(-a[2])
    zb = wp.float64(-b[2])
    zc = wp.float64(-c[2])
    half_w = wp.float64(p.width) * wp.float64(0.5)
    half_h = wp.float64(p.height) * wp.float64(0.5)
    ax = half_w + wp.float64(a[0]) / za * p.sx
    ay = half_h - wp.float64(a[1]) / za * p.sy
    bx = half_w + wp.float64(b[0]) / zb * p.sx
    by = half_h - wp.float64(b[1]) / zb * p.sy
    cx = half_w + wp.float64(c[0]) / zc * p.sx
    cy = half_h - wp.float64(c[1]) / zc * p.sy

    area = edge_eval(ax, ay, bx, by, cx, cy)
    if not (wp.abs(area) > wp.float64(0.0)):
        return  # degenerate on screen, or not a number
    if area < wp.float64(0.0):  # both faces drawn: orient every triangle positively
        tx = bx
        ty = by
        tz = zb
        bx = cx
        by = cy
        zb = zc
        cx = tx
        cy = ty
        zc = tz
        area = -area

    fmin_x = wp.min(ax, wp.min(bx, cx))
    fmax_x = wp.max(ax, wp.max(bx, cx))
    fmin_y = wp.min(ay, wp.min(by, cy))
    fmax_y = wp.max(ay, wp.max(by, cy))
    # pixel centres i + 0.5 inside [min, max]
    lim_w = wp.float64(p.width)
    lim_h = wp.float64(p.height)
    if not (fmax_x >= wp.float64(0.0) and fmax_y >= wp.float64(0.0) and fmin_x <= lim_w and fmin_y <= lim_h):
        return
    i0 = wp.max(int(wp.ceil(fmin_x - wp.float64(0.5))), 0)
    i1 = wp.min(int(wp.floor(fmax_x - wp.float64(0.5))), p.width - 1)
    j0 = wp.max(int(wp.ceil(fmin_y - wp.float64(0.5))), 0)
    j1 = wp.min(int(wp.floor(fmax_y - wp.float64(0.5))), p.height - 1)

    inv_area = wp.float64(1.0) / area
    iza = wp.float64(1.0) / za
    izb = wp.float64(1.0) / zb
    izc = wp.float64(1.0) / zc
    far = wp.float64(p.far)
    near = wp.float64(p.near)
    tri_bits = wp.int64(tri)

    for j in range(j0, j1 + 1):
        py = wp.float64(j) + wp.float64(0.5)
        for i in range(i0, i1 + 1):
            px = wp.float64(i) + wp.float64(0.5)
            w0 = edge_eval(bx, by, cx, cy, px, py)
            if not edge_inside(w0, cx - bx, cy - by):
                continue
            w1 = edge_eval(cx, cy, ax, ay, px, py)
            if not edge_inside(w1, ax - cx, ay - cy):
                continue
            w2 = edge_eval(ax, ay, bx, by, px, py)
            if not edge_inside(w2, bx - ax, by - ay):
                continue
            # perspective-correct depth: 1/z is affine in screen space
            inv_z = (w0 * iza + w1 * izb + w2 * izc) * inv_area
            depth = wp.float64(1.0) / inv_z
            if depth > far or depth < near * wp.float64(0.999):
                continue
            if behind.shape[0] > 1:
                inv_front = behind[j * p.width + i, 0]
                if inv_front <= 0.0 or float(inv_z) >= inv_front * EXIT_GAP:
                    continue
            key = (wp.int64(float_bits(float(depth))) << wp.int64(32)) | tri_bits
            wp.atomic_min(out_key, j, i, key)


# ------------------------------------------------------------------------------------------------
# Kernels


@wp.kernel
def transform_vertices(first: int, view: wp.mat44, vertices: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = first + wp.tid()
    out[i] = to_camera(view, vertices[i])


@wp.kernel
def rasterize_triangles(p: RasterParams, cam_vertices: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                        first: int, stride: int, out_key: wp.array2d(dtype=wp.int64), behind: wp.array2d(dtype=float)):
    # triangles first, first + stride, ...: worker k of T takes every T-th triangle, so a mesh of a
    # few huge triangles (a floor) is shared between workers instead of landing on one
    tri = first + wp.tid() * stride
    f = faces[tri]
    a = cam_vertices[f[0]]
    b = cam_vertices[f[1]]
    c = cam_vertices[f[2]]
    if behind.shape[0] > 1 and wp.dot(wp.cross(b - a, c - a), a) <= 0.0:
        return  # the exit layer takes only triangles whose winding faces away from the camera
    # signed distance in front of the near plane (z = -near); > 0 is visible
    da = -a[2] - p.near
    db = -b[2] - p.near
    dc = -c[2] - p.near
    if da <= 0.0 and db <= 0.0 and dc <= 0.0:
        return
    if -a[2] > p.far and -b[2] > p.far and -c[2] > p.far:
        return
    if da > 0.0 and db > 0.0 and dc > 0.0:
        raster_triangle(p, a, b, c, tri, out_key, behind)
        return
    # Near-plane clipping (Sutherland-Hodgman against one plane): rotate so the lone vertex is first.
    n_in = int(da > 0.0) + int(db > 0.0) + int(dc > 0.0)
    v0 = a
    v1 = b
    v2 = c
    d0 = da
    d1 = db
    d2 = dc
    lone_inside = n_in == 1
    if (d1 > 0.0) == lone_inside and (d0 > 0.0) != lone_inside:
        v0 = b
        v1 = c
        v2 = a
        d0 = db
        d1 = dc
        d2 = da
    elif (d2 > 0.0) == lone_inside and (d0 > 0.0) != lone_inside:
        v0 = c
        v1 = a
        v2 = b
        d0 = dc
        d1 = da
        d2 = db
    if lone_inside:
        # v0 inside, v1 and v2 outside -> one triangle
        raster_triangle(p, v0, clip_edge(v0, v1, d0, d1), clip_edge(v0, v2, d0, d2), tri, out_key, behind)
    else:
        # v0 outside, v1 and v2 inside -> quad (v1, v2, q2, q1) as two triangles
        q1 = clip_edge(v1, v0, d1, d0)
        q2 = clip_edge(v2, v0, d2, d0)
        raster_triangle(p, v1, v2, q2, tri, out_key, behind)
        raster_triangle(p, v1, q2, q1, tri, out_key, behind)


@wp.func(inline=True)
def visible_key(keys: wp.array3d(dtype=wp.int64), row: int, col: int) -> wp.int64:
    k = keys[0, row, col]
    for t in range(1, keys.shape[0]):
        k = wp.min(k, keys[t, row, col])
    return k


@wp.kernel
def resolve_exits(row0: int, keys: wp.array3d(dtype=wp.int64), gb_prim: wp.array2d(dtype=wp.int32),
                  cam_vertices: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                  face_group: wp.array(dtype=wp.int32), plane: wp.array2d(dtype=float),
                  out_exit: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    pix = row * keys.shape[2] + col
    k = visible_key(keys, row, col)
    tri = gb_prim[row, col]
    depth = float(0.0)
    if k != _EMPTY_KEY and tri >= 0:
        f = faces[tri]
        a = cam_vertices[f[0]]
        # a closed surface seen from outside: the visible triangle's winding faces the camera, and the
        # exit is on the same mesh (another mesh's back face behind an open surface says nothing)
        same = True
        if face_group.shape[0] == faces.shape[0]:
            same = face_group[tri] == face_group[wp.int32(k & _TRI_MASK)]
        if same and wp.dot(wp.cross(cam_vertices[f[1]] - a, cam_vertices[f[2]] - a), a) < 0.0:
            depth = bits_float(wp.int32(k >> wp.int64(32)))
    for e in range(3):
        out_exit[pix, e] = plane[pix, e]
    out_exit[pix, 3] = depth


@wp.kernel
def copy_plane(plane: wp.array2d(dtype=float), out_rows: wp.array2d(dtype=float)):
    """``exit``'s rows without exits: the plane, then 0."""
    pix = wp.tid()
    for e in range(3):
        out_rows[pix, e] = plane[pix, e]
    out_rows[pix, 3] = 0.0


@wp.kernel
def merge_keys(keys: wp.array3d(dtype=wp.int64), out_key: wp.array2d(dtype=wp.int64)):
    row, col = wp.tid()
    out_key[row, col] = visible_key(keys, row, col)


@wp.func(inline=True)
def depth_plane(p: RasterParams, pos: wp.vec3, ng: wp.vec3) -> wp.vec3:
    """Inverse depth of the plane through pos with normal ng as an affine function of the screen
    position: (1/depth at pos, d/dcol, d/drow). For the plane n.x = n.P the point on the ray
    (x tan_x, y tan_y, -1) t has 1/t = (n.(x tan_x, y tan_y, -1)) / (n.P), affine in x and y; an
    edge-on plane (n.P = 0) gets zero slopes."""
    npd = wp.dot(ng, pos)
    inv = -1.0 / pos[2]
    if wp.abs(npd) < 1.0e-12:
        return wp.vec3(inv, 0.0, 0.0)
    inv_npd = 1.0 / npd
    return wp.vec3(inv, ng[0] * p.pix_x * inv_npd, -ng[1] * p.pix_y * inv_npd)


@wp.func(inline=True)
def pixel_ray(p: RasterParams, row: int, col: int) -> wp.vec3:
    return wp.vec3((float(col) + 0.5) * p.pix_x - p.tan_x, p.tan_y - (float(row) + 0.5) * p.pix_y, -1.0)


@wp.func(inline=True)
def facing_normal(raw: wp.vec3, pos: wp.vec3) -> wp.vec3:
    """The unit geometric normal from a triangle's edge cross product raw (camera space), turned
    towards the camera at pos."""
    ng = wp.normalize(raw)
    if wp.dot(ng, pos) > 0.0:
        ng = -ng
    return ng


@wp.kernel
def resolve_pixels(row0: int, p: RasterParams, keys: wp.array3d(dtype=wp.int64), cam_vertices: wp.array(dtype=wp.vec3),
                   faces: wp.array(dtype=wp.vec3i), corner_normals: wp.array(dtype=wp.vec3),
                   out_position: wp.array2d(dtype=wp.vec3), out_sh_normal: wp.array2d(dtype=wp.vec3),
                   out_prim: wp.array2d(dtype=wp.int32),
                   out_plane: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    pix = row * p.width + col
    k = visible_key(keys, row, col)
    if k == _EMPTY_KEY:
        out_position[row, col] = wp.vec3(0.0)
        out_sh_normal[row, col] = wp.vec3(0.0)
        out_prim[row, col] = -1
        for j in range(3):
            out_plane[pix, j] = 0.0
        return
    tri = int(k & _TRI_MASK)
    f = faces[tri]
    a = cam_vertices[f[0]]
    b = cam_vertices[f[1]]
    c = cam_vertices[f[2]]
    d = pixel_ray(p, row, col)
    # Exact hit of the pixel-centre ray with the triangle (Moller-Trumbore; float32 keeps the depth
    # within ~1e-6 relative of a float64 ray cast). The barycentrics interpolate the normals; they may
    # stray outside [0, 1] by rounding, so clamp.
    e1 = b - a
    e2 = c - a
    pv = wp.cross(d, e2)
    det = wp.dot(e1, pv)
    t = float(-1.0)
    u = float(0.0)
    v = float(0.0)
    if det != 0.0:
        inv = 1.0 / det
        s = -a
        u = wp.dot(s, pv) * inv
        q = wp.cross(s, e1)
        v = wp.dot(d, q) * inv
        t = wp.dot(e2, q) * inv
    if t <= 0.0:
        # edge-on triangle (the ray lies in its plane): use the rasterized depth
        t = bits_float(wp.int32(k >> wp.int64(32)))
    u = wp.clamp(u, 0.0, 1.0)
    v = wp.clamp(v, 0.0, 1.0 - u)
    w = 1.0 - u - v
    pos = d * t

    raw = wp.cross(e1, e2)
    ng = facing_normal(raw, pos)
    rot = wp.mat33(p.view[0, 0], p.view[0, 1], p.view[0, 2],
                   p.view[1, 0], p.view[1, 1], p.view[1, 2],
                   p.view[2, 0], p.view[2, 1], p.view[2, 2])
    ns = rot * (corner_normals[3 * tri] * w + corner_normals[3 * tri + 1] * u + corner_normals[3 * tri + 2] * v)
    if wp.dot(ng, raw) < 0.0:  # ng was turned: the camera sees the back face,
        ns = -ns  # and the shading normal turns with it
    ln = wp.length(ns)
    if ln > 1.0e-12:
        ns = ns * (1.0 / ln)
    else:
        ns = ng
    out_position[row, col] = pos
    out_sh_normal[row, col] = ns
    out_prim[row, col] = tri
    plane = depth_plane(p, pos, ng)
    out_plane[pix, 0] = plane[0]
    out_plane[pix, 1] = plane[1]
    out_plane[pix, 2] = plane[2]


# Resolve across pixel lanes (occlusion.common: "pixel lanes"): on CPU a thread resolves CPU_LANES
# consecutive pixels with every branch turned into a select, so that the lane loops run in SIMD
# registers; the options leave out -ffp-contract=fast so that every result keeps the bits of
# resolve_pixels (which CUDA runs: one pixel per thread).
RESOLVE_OPTIONS = {"enable_backward": False, "cpu_compiler_flags": SIMD_OPTIONS["cpu_compiler_flags"].replace(
    " -ffp-contract=fast", "")}


@functools.cache
def resolve_lanes_kernel(lanes: int) -> wp.Kernel:
    Keys = wp.types.vector(length=lanes, dtype=wp.int64)
    Ints = wp.types.vector(length=lanes, dtype=wp.int32)
    Out = wp.types.matrix(shape=(9, lanes), dtype=wp.float32)  # position, shading normal, depth plane

    def resolve_lanes(row0: int, p: RasterParams, keys: wp.array3d(dtype=wp.int64),
                      cam_vertices: wp.array2d(dtype=float), faces: wp.array2d(dtype=wp.int32),
                      corner_normals: wp.array2d(dtype=float), out_position: wp.array2d(dtype=wp.vec3),
                      out_sh_normal: wp.array2d(dtype=wp.vec3), out_prim: wp.array2d(dtype=wp.int32),
                      out_plane: wp.array2d(dtype=float)):
        r, group = wp.tid()
        row = row0 + r
        c0 = group * wp.static(lanes)
        # visible_key, one worker's buffer at a time so that each loop over the lanes is innermost
        key = Keys()
        j = int(0)
        while j < wp.static(lanes):
            key[j] = keys[0, row, wp.min(c0 + j, p.width - 1)]
            j += 1
        for worker in range(1, keys.shape[0]):
            j = int(0)
            while j < wp.static(lanes):
                key[j] = wp.min(key[j], keys[worker, row, wp.min(c0 + j, p.width - 1)])
                j += 1
        prim = Ints()
        out = Out()
        j = int(0)
        while j < wp.static(lanes):  # resolve_pixels with selects for its branches
            col = wp.min(c0 + j, p.width - 1)
            k = key[j]
            empty = k == _EMPTY_KEY
            tri = wp.where(empty, 0, int(k & _TRI_MASK))
            i0 = faces[tri, 0]
            i1 = faces[tri, 1]
            i2 = faces[tri, 2]
            a = wp.vec3(cam_vertices[i0, 0], cam_vertices[i0, 1], cam_vertices[i0, 2])
            b = wp.vec3(cam_vertices[i1, 0], cam_vertices[i1, 1], cam_vertices[i1, 2])
            c = wp.vec3(cam_vertices[i2, 0], cam_vertices[i2, 1], cam_vertices[i2, 2])
            d = pixel_ray(p, row, col)
            e1 = b - a
            e2 = c - a
            pv = wp.cross(d, e2)
            det = wp.dot(e1, pv)
            inv = 1.0 / wp.where(det != 0.0, det, 1.0)
            s = -a
            q = wp.cross(s, e1)
            u = wp.where(det != 0.0, wp.dot(s, pv) * inv, 0.0)
            v = wp.where(det != 0.0, wp.dot(d, q) * inv, 0.0)
            t = wp.where(det != 0.0, wp.dot(e2, q) * inv, -1.0)
            t = wp.where(t <= 0.0, bits_float(wp.int32(k >> wp.int64(32))), t)
            u = wp.clamp(u, 0.0, 1.0)
            v = wp.clamp(v, 0.0, 1.0 - u)
            w = 1.0 - u - v
            pos = d * t
            raw = wp.cross(e1, e2)
            # facing_normal and the normal steps of resolve_pixels with scalar selects: a select of
            # a whole vec3 (and wp.normalize's branch) would keep the loop scalar
            lr = wp.length(raw)
            lr = wp.where(lr > 0.0, lr, 1.0)  # as wp.normalize: a degenerate raw stays 0
            ng = wp.vec3(raw[0] / lr, raw[1] / lr, raw[2] / lr)
            ng = ng * wp.where(wp.dot(ng, pos) > 0.0, -1.0, 1.0)
            rot = wp.mat33(p.view[0, 0], p.view[0, 1], p.view[0, 2],
                           p.view[1, 0], p.view[1, 1], p.view[1, 2],
                           p.view[2, 0], p.view[2, 1], p.view[2, 2])
            n0 = wp.vec3(corner_normals[3 * tri, 0], corner_normals[3 * tri, 1], corner_normals[3 * tri, 2])
            n1 = wp.vec3(corner_normals[3 * tri + 1, 0], corner_normals[3 * tri + 1, 1], corner_normals[3 * tri + 1, 2])
            n2 = wp.vec3(corner_normals[3 * tri + 2, 0], corner_normals[3 * tri + 2, 1], corner_normals[3 * tri + 2, 2])
            ns = rot * (n0 * w + n1 * u + n2 * v)
            ns = ns * wp.where(wp.dot(ng, raw) < 0.0, -1.0, 1.0)
            ln = wp.length(ns)
            keep = ln > 1.0e-12
            ns = ns * (1.0 / wp.where(keep, ln, 1.0))
            npd = wp.dot(ng, pos)
            inv_npd = 1.0 / wp.where(wp.abs(npd) < 1.0e-12, 1.0, npd)
            edge_on = wp.abs(npd) < 1.0e-12
            prim[j] = wp.where(empty, -1, tri)
            out[0, j] = wp.where(empty, 0.0, pos[0])
            out[1, j] = wp.where(empty, 0.0, pos[1])
            out[2, j] = wp.where(empty, 0.0, pos[2])
            out[3, j] = wp.where(empty, 0.0, wp.where(keep, ns[0], ng[0]))
            out[4, j] = wp.where(empty, 0.0, wp.where(keep, ns[1], ng[1]))
            out[5, j] = wp.where(empty, 0.0, wp.where(keep, ns[2], ng[2]))
            out[6, j] = wp.where(empty, 0.0, -1.0 / pos[2])
            out[7, j] = wp.where(empty or edge_on, 0.0, ng[0] * p.pix_x * inv_npd)
            out[8, j] = wp.where(empty or edge_on, 0.0, -ng[1] * p.pix_y * inv_npd)
            j += 1
        j = int(0)
        while j < wp.static(lanes):
            col = c0 + j
            if col < p.width:
                pix = row * p.width + col
                out_position[row, col] = wp.vec3(out[0, j], out[1, j], out[2, j])
                out_sh_normal[row, col] = wp.vec3(out[3, j], out[4, j], out[5, j])
                out_prim[row, col] = prim[j]
                out_plane[pix, 0] = out[6, j]
                out_plane[pix, 1] = out[7, j]
                out_plane[pix, 2] = out[8, j]
            j += 1

    module = lane_module(__name__, lanes, RESOLVE_OPTIONS)
    return wp.Kernel(resolve_lanes, key=f"resolve_lanes_{lanes}", module=wp.get_module(module))


@wp.func(inline=True)
def pixel_albedo(prim: int, face_albedo: wp.array(dtype=wp.vec3)) -> wp.vec3:
    if prim < 0:
        return wp.vec3(0.0)
    return face_albedo[prim]


@wp.kernel
def derive_attributes(row0: int, gb_position: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                      cam_vertices: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i),
                      face_albedo: wp.array(dtype=wp.vec3), out_geo_normal: wp.array2d(dtype=wp.vec3),
                      out_depth: wp.array2d(dtype=float), out_albedo: wp.array2d(dtype=wp.vec3),
                      out_coverage: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    prim = gb_prim[row, col]
    covered = prim >= 0
    pos = gb_position[row, col]
    ng = wp.vec3(0.0)
    if covered:
        f = faces[prim]
        a = cam_vertices[f[0]]
        ng = facing_normal(wp.cross(cam_vertices[f[1]] - a, cam_vertices[f[2]] - a), pos)
    out_geo_normal[row, col] = ng
    out_depth[row, col] = wp.where(covered, -pos[2], 0.0)
    out_albedo[row, col] = pixel_albedo(prim, face_albedo)
    out_coverage[row, col] = wp.where(covered, 1.0, 0.0)


@wp.func(inline=True)
def motion_of(p: RasterParams, x: wp.vec3, row: int, col: int) -> wp.vec2:
    """Pixel (row, col)'s motion vector (GBuffer.motion) when its point is x in the camera space of
    the previous frame (p): x's projection there minus the pixel's centre; 0 behind that camera."""
    ahead = x[2] < 0.0
    iz = -1.0 / wp.where(ahead, x[2], -1.0)
    # scalar selects: one of a whole vector keeps a lane loop (temporal's blend) scalar
    return wp.vec2(wp.where(ahead, 0.5 * float(p.width) + x[0] * iz * float(p.sx) - (float(col) + 0.5), 0.0),
                   wp.where(ahead, 0.5 * float(p.height) - x[1] * iz * float(p.sy) - (float(row) + 0.5), 0.0))


@wp.kernel
def reproject_pixels(row0: int, p: RasterParams, gb_position: wp.array2d(dtype=wp.vec3),
                     gb_normal: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                     face_group: wp.array(dtype=wp.int32), to_prev: wp.array(dtype=wp.mat44),
                     out_motion: wp.array2d(dtype=wp.vec2), out_prev_position: wp.array2d(dtype=wp.vec3),
                     out_prev_normal: wp.array2d(dtype=wp.vec3)):
    # p: the previous frame's camera; to_prev[face_group[tri]]: the rigid map from this frame's
    # camera space to the previous one's for the triangle's mesh (its motion and the camera's)
    r, col = wp.tid()
    row = row0 + r
    tri = gb_prim[row, col]
    if tri < 0:
        out_motion[row, col] = wp.vec2(0.0)
        out_prev_position[row, col] = wp.vec3(0.0)
        out_prev_normal[row, col] = wp.vec3(0.0)
        return
    m = to_prev[face_group[tri]]
    x = wp.transform_point(m, gb_position[row, col])
    out_motion[row, col] = motion_of(p, x, row, col)
    out_prev_position[row, col] = x
    out_prev_normal[row, col] = wp.transform_vector(m, gb_normal[row, col])


# ------------------------------------------------------------------------------------------------
# Python wrappers


VERTEX_TILE = 1 << 16  # vertices a tile of ``camera_vertices`` carries at least


def camera_vertices(scene: DeviceScene, params: RasterParams) -> wp.array:
    """The scene's vertices in camera space, transformed once per frame: every triangle that shares
    a vertex then sees the bit-identical point, and neither rasterizer nor resolve transforms."""
    device = scene.vertices.device
    out = buffers.empty(scene.vertices.shape[0], wp.vec3, device)

    def work(_k: int, b: int, e: int) -> None:
        wp.launch(transform_vertices, dim=e - b, inputs=[b, params.view, scene.vertices, out], device=device)

    # under VERTEX_TILE vertices a tile runs in the calling thread: handing 15k vertices (figure1) to
    # the pool cost more than transforming them
    n = scene.vertices.shape[0]
    run_tiles(work, n, device, max_tiles=n // VERTEX_TILE)
    return out


def _raster_keys(verts: wp.array, faces: wp.array, camera: Camera, behind: wp.array) -> wp.array:
    """(tiles, H, W) int64 keys of `faces` rasterized with `behind` (``rasterize_triangles``)."""
    device = verts.device
    params = raster_params(camera)
    n = faces.shape[0]
    tiles = 1 if n < 4096 else tile_count(device)
    keys = buffers.empty((tiles, camera.height, camera.width), wp.int64, device)

    def work(k: int, _b: int, _e: int) -> None:
        keys[k].fill_(wp.int64(EMPTY_KEY))  # each worker clears its own buffer, in parallel
        if n:
            wp.launch(rasterize_triangles, dim=(n - k + tiles - 1) // tiles,
                      inputs=[params, verts, faces, k, tiles, keys[k], behind], device=device)

    run_tiles(work, tiles, device)
    return keys


def exit_layer(g: GBuffer) -> wp.array:
    """(H * W, 4) float32, row-major pixels: ``GBuffer.plane``'s row, then the depth of where the
    pixel ray leaves the closed surface it sees, the nearest triangle behind the visible one (by more
    than ``EXIT_GAP``) whose winding faces away from the camera; 0 where there is none or the visible triangle itself faces
    away (an open surface or one seen from inside). The occluder's thickness along the ray, which
    the visibility bitmask otherwise guesses (docs/horizon.md, "Exit layer"). Needs meshes whose
    winding is counter-clockwise seen from outside, as their normals say. With ``GBuffer.face_group``
    the exit must lie on the visible triangle's mesh."""
    device = g.device
    ensure_loaded(__name__, device)
    keys = _raster_keys(g.vertices, g.faces, g.camera, g.plane)
    out = buffers.empty((g.shape[0] * g.shape[1], 4), float, device)
    groups = g.face_group if g.face_group is not None else buffers.placeholder(1, wp.int32, device)
    launch_rows(resolve_exits, g.shape, [keys, g.prim_index, g.vertices, g.faces, groups, g.plane, out], device)
    return out


def plane_rows(g: GBuffer) -> wp.array:
    """``exit_layer``'s (H * W, 4) layout with no exits (column 3 all 0), for the bitmask without the
    exit layer."""
    ensure_loaded(__name__, g.device)
    out = buffers.empty((g.plane.shape[0], 4), float, g.device)
    wp.launch(copy_plane, dim=g.plane.shape[0], inputs=[g.plane, out], device=g.device)
    return out


def rasterize(scene: DeviceScene, camera: Camera) -> VisBuffer:
    """Rasterize all triangles of `scene` for `camera` into a visibility buffer."""
    device = scene.vertices.device
    ensure_loaded(__name__, device)
    verts = camera_vertices(scene, raster_params(camera))
    keys = _raster_keys(verts, scene.faces, camera, buffers.placeholder((1, 3), float, device))
    return VisBuffer(keys, camera, verts)


def resolve_gbuffer(vis: VisBuffer, scene: DeviceScene) -> GBuffer:
    """Per pixel: exact camera-space surface point, normals, depth, albedo and triangle id."""
    device = vis.keys.device
    ensure_loaded(__name__, device)
    cam = vis.camera
    shape = (cam.height, cam.width)
    params = raster_params(cam)
    g = GBuffer(
        position=buffers.empty(shape, wp.vec3, device),
        sh_normal=buffers.empty(shape, wp.vec3, device),
        prim_index=buffers.empty(shape, wp.int32, device),
        plane=buffers.empty((shape[0] * shape[1], 3), float, device),
        face_albedo=scene.face_albedo,
        vertices=vis.vertices,
        faces=scene.faces,
        camera=cam,
        face_group=scene.face_group,
    )
    outputs = [g.position, g.sh_normal, g.prim_index, g.plane]
    lanes = pixel_lanes(device)
    if lanes > 1 and scene.n_triangles:  # the lanes read triangle 0 for empty pixels: there must be one
        launch_rows(resolve_lanes_kernel(lanes), shape, [params, vis.keys, vis.vertices.view(float),
                                                         scene.faces.view(wp.int32), scene.corner_normals.view(float),
                                                         *outputs], device, lanes)
    else:
        launch_rows(resolve_pixels, shape, [params, vis.keys, vis.vertices, scene.faces, scene.corner_normals,
                                            *outputs], device)
    return g


def reproject(g: GBuffer, face_group: wp.array, to_prev: np.ndarray, prev_camera: Camera) -> GBuffer:
    """Set `g`'s ``motion``, ``prev_position`` and ``prev_normal`` (GBuffer) for the previous frame
    seen by `prev_camera` (its image size must be `g`'s). Motion is rigid per group of triangles:
    `face_group` (F,) int32 the group of each flattened triangle, `to_prev` (G, 4, 4) the map from
    this frame's camera space to the previous frame's for each group (``Scene.face_groups``, ``Scene.motion_to``)."""
    device = g.device
    if (prev_camera.height, prev_camera.width) != g.shape:
        raise ValueError(f"the previous camera's image is {prev_camera.width}x{prev_camera.height}, "
                         f"this frame's {g.shape[1]}x{g.shape[0]}")
    ensure_loaded(__name__, device)
    g.motion = buffers.empty(g.shape, wp.vec2, device)
    g.prev_position = buffers.empty(g.shape, wp.vec3, device)
    g.prev_normal = buffers.empty(g.shape, wp.vec3, device)
    mats = wp.array(np.ascontiguousarray(to_prev, np.float32).reshape(-1, 4, 4), dtype=wp.mat44, device=device)
    launch_rows(reproject_pixels, g.shape, [raster_params(prev_camera), g.position, g.sh_normal, g.prim_index,
                                            face_group, mats, g.motion, g.prev_position, g.prev_normal], device)
    return g
