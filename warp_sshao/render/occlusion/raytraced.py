"""Ray-traced truth: ``gt`` (the SH vectors SSSHO approximates) and ``reference`` (the image that is
not band-limited), both with the signature of the screen-space methods,
``fn(gbuffer, frame, settings) -> OcclusionResult``.

Geometry. The scene's triangles are transformed to CAMERA space by a small Warp kernel (the very
``raster.to_camera`` float32 arithmetic the rasterizer used, so the BVH's triangles are bit-identical
to the ones the G-buffer points were intersected with) and put into a ``wp.Mesh`` (SAH BVH). The mesh
is cached per device for the last (scene arrays, view matrix): a second method on the same frame
reuses it; a change of the arrays' contents or of the camera rebuilds it.

Rays. Every covered pixel traces K = ``settings.gt_rays`` rays from its exact surface point (the
G-buffer position) over the UPPER hemisphere of the SHADING normal n (``tangent_frame(n)``). The
square is stratified into the a x b cells of ``sampling.coarse_grid(K)`` (a 16 x 16 grid for 256
rays; a 1 x K strip when K is prime), ray i takes cell i, jittered by ``wp.randf`` from
``wp.rand_init(settings.seed, row * width + col)``, and is mapped by
``square_to_uniform_hemisphere`` (uniform pdf 1 / (2 pi)). A ray is occluded when it hits any
triangle within the occlusion radius R (``frame.radius``; R = inf uses a large finite max_t), which is
``wp.mesh_query_ray_anyhit`` (the any-hit form of ``mesh_query_ray``: visibility needs no closest hit).

Estimators: the family of ``common`` (control variate "open minus occluded", self-normalised
cosine weights c_i = cos_i / sum_j cos_j):
    shV_k = H_k(n) - (2 pi / K) sum_{occluded i} Y_k(w_i)
    shT_k = C_k(n) - sum_{occluded i} c_i Y_k(w_i),      ao = shT_0 / Y0 = 1 - sum_{occluded} c_i
so an unoccluded pixel gets the exact open-hemisphere / clamped-cosine projections in every band,
ao lies in [0, 1], and the estimate is consistent (stratified: error ~ K^-3/4 where the visibility
has edges).

Self-intersection. Rays start at x + eps * n_g (n_g the GEOMETRIC normal, towards the camera), with
    eps = EPS_REL * m + EPS_ABS * D,
m the largest absolute camera-space coordinate of x and of its own triangle's vertices, D the diagonal
of the camera-space mesh's bounding box. Why: x is a float64 ray/triangle hit rounded to float32, and
the watertight (Woop) ray/triangle test works on vertex-minus-origin differences in float32, so both
errors are a few ulps of the coordinates involved, ~6e-8 * m. EPS_REL = 1e-5 is ~170 such ulps:
measured on tilted planes 40 to 10^4 units across (tessellated and not), self-hits appear with
EPS_REL <= 1e-7 and never from 1e-6 up (absolute term off), so this is a 10x margin, and it is small enough (1e-5 of
the distance to the camera) that no visible contact occlusion is lost. The absolute term (1e-7 of
the scene's size) only guards degenerate inputs (m ~ 0). The offset is along n_g, not n: it is the surface's plane that
must be left. (The mesh's vertices are bit-identical to the rasterizer's, so n_g and x refer to
exactly the triangle the BVH holds.)

Rays below the geometric tangent plane. Where the interpolated shading normal n differs from n_g,
some upper-hemisphere directions of n point below the triangle's plane. They are traced like the
others and count among the K rays: they normally hit the surface itself (at distance
eps / |n_g . w|) and so are occluded, which is what the real (flat-faceted) surface does. On a convex
tessellation a grazing one may pass beyond its triangle and escape; both cases carry weight
cos_i <= sin(angle(n, n_g)), i.e. little.

Reference. Exit radiance = albedo / pi * int V(w) L(w) max(0, n.w) dw with the actual lights and the
same V (within R, upper hemisphere of n):
  * each distant cap light (axis = frame.world_to_camera @ direction, radiance L_c = light.radiance,
    solid angle Omega): M = K directions stratified the same way and mapped by
    ``square_to_uniform_cone`` around the axis; directions with n.w <= 0 contribute 0 and are not
    traced. When the whole cap is above the shading horizon (n.axis >= sin alpha) the open integral
    int_cap n.w dw = pi sin^2(alpha) (n.axis) is known and the estimate is "open minus occluded"
    (exact for an unshadowed light: albedo * color * n.axis / pi); otherwise plain MC
    (Omega / M) sum_visible n.w_j.
  * sky and environment: the K hemisphere rays, sum_i c_i V_i (sky + env(w_i)), the environment
    looked up per ray in the kernel (nearest texel of its lat-long map, the ``Environment.lookup``
    convention, after rotating w back to world space).
The result also carries ao / shV / shT of the same hemisphere rays (bit-identical to ``gt``).

One bounce (``Settings.indirect`` "on" / "onscreen"; the definition, estimator and on-screen test
are docs/method.md's "Indirect light"): an occluded hemisphere ray also takes its closest hit y
(``wp.mesh_query_ray``), y's direct exit radiance is estimated with one cosine-distributed ray (plus,
for the reference, one shadow ray per light), and ``OcclusionResult.indirect`` = albedo(x) *
sum_i c_i Lo(y_i), from a random stream of its own (the direct outputs do not change with it).

Work is tiled over blocks of rows (at most 16 rows and about 2^19 rays per launch on CPU; a row
with more rays is split into column spans) pulled by the ``parallel`` pool's workers, so every core
traces; a tqdm bar (frame.progress) advances per launch, and an interrupt (KeyboardInterrupt in the
main thread, or any exception in a worker) stops the workers after their current launch.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from ...runtime.parallel import ensure_loaded, run_items, tile_count
from ...sampling import (
    coarse_grid,
    square_to_cosine_hemisphere,
    square_to_uniform_cone,
    square_to_uniform_hemisphere,
    tangent_frame,
)
from ...settings import Settings
from ...sh import (
    clamped_cosine_zonal,
    hemisphere_zonal,
    sh_basis,
    sh_dot,
    sh_zonal_rotate,
    vec16,
)
from ..raster import GBuffer, raster_params, to_camera
from .common import K0_INV, Frame, OcclusionResult, zonal_vec4

EPS_REL = 1.0e-5  # ray-origin offset per unit of coordinate magnitude (see module docstring)
EPS_ABS = 1.0e-7  # ... plus this fraction of the mesh's bounding-box diagonal
INF_MAX_T = 1.0e30  # max_t of an infinite occlusion radius
ROWS_PER_BLOCK = 16  # at most this many rows per launch on CPU (the progress bar's step) ...
RAYS_PER_LAUNCH_CPU = 1 << 19  # ... and at most about this many rays (~0.1-0.3 s on one core), so an
# interrupt is honoured within one such launch; a row with more rays is split into column spans
RAYS_PER_LAUNCH_CUDA = 1 << 27  # CUDA: big launches, still bounded (display watchdogs)
MAX_RECORD = 1 << 24  # at most this many rays in a recorded (debug) trace
ONSCREEN_DEPTH_TOL = 1.0e-3  # relative depth difference (beside one pixel's) within which a sender is the G-buffer's surface

_PI = wp.constant(math.pi)
_TWO_PI = wp.constant(2.0 * math.pi)
_ONE_MINUS_ULP = wp.constant(0.99999994)  # largest float32 below 1: keeps z = 1 - u1 > 0


@wp.struct
class TraceParams:
    mesh: wp.uint64
    width: int
    seed: int
    rays: int  # K hemisphere rays per pixel
    grid_a: int  # coarse_grid(K): a cells along u1, b along u2
    grid_b: int
    bands: int
    max_t: float
    eps_rel: float
    eps_abs: float  # absolute part of the offset (EPS_ABS * diagonal)
    two_pi_over_k: float
    open_v: wp.vec4
    open_t: wp.vec4
    shade: int  # 1: reference radiance
    n_lights: int
    light_rays: int  # M per light
    light_a: int
    light_b: int
    sky: wp.vec3
    has_env: int
    env_w: int
    env_h: int
    cam_to_world: wp.mat33
    record: int  # 1: write every ray's direction and visibility (tests, debugging)
    want_shv: int  # 0: shV is not wanted (frame.want_shv) and not written
    indirect: int  # 0 off, 1 every sender, 2 on-screen senders only
    sec_lights: int  # distant lights a sender samples itself (reference; gt's are in its SH lighting)
    sh_r: vec16  # gt: camera-space lighting SH per colour, the senders' band-limited light
    sh_g: vec16
    sh_b: vec16
    height: int
    near: float
    tan_x: float
    tan_y: float
    pix_x: float  # a pixel's size on the plane z = -1 (raster_params)
    pix_y: float
    depth_tol: float


@wp.kernel
def transform_points(view: wp.mat44, src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = to_camera(view, src[i])


@wp.func
def stratum(i: int, a: int, b: int, xi1: float, xi2: float) -> wp.vec2:
    """Point of cell i of the a x b grid of the unit square (cell (i % a, i / a)), jittered by xi."""
    cx = i % a
    cy = i // a
    u1 = wp.min((float(cx) + xi1) / float(a), _ONE_MINUS_ULP)
    u2 = (float(cy) + xi2) / float(b)
    return wp.vec2(u1, u2)


@wp.func
def env_radiance(p: TraceParams, env: wp.array2d(dtype=wp.vec3), w: wp.vec3) -> wp.vec3:
    """Sky plus the environment's texel in camera-space direction w (Environment.lookup convention,
    world +Y up: theta = acos(y), phi = atan2(x, -z) mod 2 pi)."""
    out = p.sky
    if p.has_env != 0:
        d = p.cam_to_world * w
        theta = wp.acos(wp.clamp(d[1], -1.0, 1.0))
        phi = wp.atan2(d[0], -d[2])
        if phi < 0.0:
            phi = phi + _TWO_PI
        j = wp.clamp(int(theta * (float(p.env_h) / _PI)), 0, p.env_h - 1)
        i = wp.clamp(int(phi * (float(p.env_w) / _TWO_PI)), 0, p.env_w - 1)
        out = out + env[j, i]
    return out


@wp.func
def abs_max(v: wp.vec3) -> float:
    return wp.max(wp.abs(v[0]), wp.max(wp.abs(v[1]), wp.abs(v[2])))


@wp.func
def triangle_extent(points: wp.array(dtype=wp.vec3), indices: wp.array(dtype=wp.int32), tri: int, x: wp.vec3) -> float:
    """Largest absolute coordinate of x and of triangle tri's vertices (the ray-origin offset's scale)."""
    m = abs_max(x)
    m = wp.max(m, abs_max(points[indices[3 * tri]]))
    m = wp.max(m, abs_max(points[indices[3 * tri + 1]]))
    return wp.max(m, abs_max(points[indices[3 * tri + 2]]))


@wp.func
def on_screen(p: TraceParams, gb_prim: wp.array2d(dtype=wp.int32), gb_plane: wp.array2d(dtype=float),
              y: wp.vec3, ng: wp.vec3) -> bool:
    """Whether the camera sees sender y on the side ng (the side the bounce ray hit): y is in front
    of the near plane, projects inside the image, that side faces the camera, and the pixel's visible
    triangle, its inverse-depth plane read at y's exact screen position, lies at y's inverse depth
    within depth_tol (relative) plus one pixel's change of both planes' inverse depth: y is the
    G-buffer's surface there, up to the pixel's resolution (a sender within a pixel of a crease or an
    edge, where the pixel centre shows the adjoining surface, counts)."""
    d = -y[2]
    npd = wp.dot(ng, y)
    if d <= p.near or npd >= 0.0:
        return False
    fc = (y[0] / d + p.tan_x) / p.pix_x  # continuous pixel coordinates: pixel (i, j) spans [i, i + 1)
    fr = (p.tan_y - y[1] / d) / p.pix_y
    if fc < 0.0 or fr < 0.0 or fc >= float(p.width) or fr >= float(p.height):
        return False
    col = int(fc)
    row = int(fr)
    if gb_prim[row, col] < 0:
        return False
    pix = row * p.width + col
    sc = gb_plane[pix, 1]
    sr = gb_plane[pix, 2]
    inv = gb_plane[pix, 0] + sc * (fc - float(col) - 0.5) + sr * (fr - float(row) - 0.5)
    # the sender's own plane's slopes (raster.depth_plane); npd < 0 here
    tol = p.depth_tol / d + wp.abs(sc) + wp.abs(sr) + (wp.abs(ng[0]) * p.pix_x + wp.abs(ng[1]) * p.pix_y) / (-npd)
    return wp.abs(inv - 1.0 / d) <= tol


@wp.func
def sender_light(p: TraceParams, origin: wp.vec3, n: wp.vec3, xi: wp.vec2, state: wp.uint32,
                 light_dir: wp.array(dtype=wp.vec3), light_cap: wp.array(dtype=wp.vec3),
                 light_radiance: wp.array(dtype=wp.vec3), env: wp.array2d(dtype=wp.vec3)) -> wp.vec3:
    """One-sample estimate of a sender's incident-light integral int V L max(0, n.w) dw / pi (its
    direct light before the albedo): one cosine-distributed ray, V within R, carrying gt's SH lighting
    or (reference) the sky and environment, plus (reference) one shadow ray per distant light drawn
    uniformly in its cap (pdf 1 / Omega)."""
    w = tangent_frame(n) * square_to_cosine_hemisphere(xi)
    e = wp.vec3(0.0)
    if not wp.mesh_query_ray_anyhit(p.mesh, origin, w, p.max_t):
        if p.shade != 0:
            e = env_radiance(p, env, w)
        else:
            y = sh_basis(w, p.bands)
            nb = p.bands * p.bands
            e = wp.vec3(sh_dot(p.sh_r, y, nb), sh_dot(p.sh_g, y, nb), sh_dot(p.sh_b, y, nb))
    for l in range(p.sec_lights):
        cap = light_cap[l]
        u = wp.vec2(wp.min(wp.randf(state), _ONE_MINUS_ULP), wp.randf(state))
        wl = tangent_frame(light_dir[l]) * square_to_uniform_cone(u, cap[0])
        c = wp.dot(n, wl)
        if c > 0.0:
            if not wp.mesh_query_ray_anyhit(p.mesh, origin, wl, p.max_t):
                e += light_radiance[l] * (c * 2.0 * cap[1])  # Omega c / pi, Omega = 2 pi (1 - cos a)
    return e


@wp.func
def bounce(p: TraceParams, origin: wp.vec3, w: wp.vec3, state: wp.uint32, points: wp.array(dtype=wp.vec3),
           indices: wp.array(dtype=wp.int32), corner_normals: wp.array(dtype=wp.vec3),
           face_albedo: wp.array(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
           gb_plane: wp.array2d(dtype=float), light_dir: wp.array(dtype=wp.vec3),
           light_cap: wp.array(dtype=wp.vec3), light_radiance: wp.array(dtype=wp.vec3),
           env: wp.array2d(dtype=wp.vec3)) -> wp.vec3:
    """Direct exit radiance Lo(y) of the closest surface y that the ray (origin, w) hits within R
    (0 when none, when y turns its back on the ray, or, on-screen only, when the camera does not see
    y). Surfaces are two-sided as in the G-buffer: y's geometric normal is turned towards the ray,
    its shading normal to that side (resolve_gbuffer's rule). `state` is this ray's own stream, so
    "on" and "onscreen" trace the same senders."""
    xi = wp.vec2(wp.min(wp.randf(state), _ONE_MINUS_ULP), wp.randf(state))
    q = wp.mesh_query_ray(p.mesh, origin, w, p.max_t)
    if not q.result:
        return wp.vec3(0.0)
    tri = q.face
    a = points[indices[3 * tri]]
    b = points[indices[3 * tri + 1]]
    c = points[indices[3 * tri + 2]]
    y = origin + w * q.t
    e1 = b - a
    e2 = c - a
    raw = wp.cross(e1, e2)
    ng = wp.normalize(raw)
    if wp.dot(ng, w) > 0.0:
        ng = -ng
    # barycentrics of y from the same ray (Moller-Trumbore), clamped like the G-buffer's
    pv = wp.cross(w, e2)
    det = wp.dot(e1, pv)
    u = float(0.0)
    v = float(0.0)
    if det != 0.0:
        s = origin - a
        u = wp.dot(s, pv) / det
        v = wp.dot(w, wp.cross(s, e1)) / det
    u = wp.clamp(u, 0.0, 1.0)
    v = wp.clamp(v, 0.0, 1.0 - u)
    rot = wp.transpose(p.cam_to_world)
    ns = rot * (corner_normals[3 * tri] * (1.0 - u - v) + corner_normals[3 * tri + 1] * u + corner_normals[3 * tri + 2] * v)
    if wp.dot(ng, raw) < 0.0:
        ns = -ns
    if wp.length(ns) > 1.0e-12:
        ns = wp.normalize(ns)
    else:
        ns = ng
    visible = wp.dot(ns, w) < 0.0  # a sender whose shading normal faces away from x sends nothing
    if visible and p.indirect == 2:
        visible = on_screen(p, gb_prim, gb_plane, y, ng)
    if not visible:
        return wp.vec3(0.0)
    o = y + ng * (p.eps_rel * triangle_extent(points, indices, tri, y) + p.eps_abs)
    e = sender_light(p, o, ns, xi, state, light_dir, light_cap, light_radiance, env)
    return wp.cw_mul(face_albedo[tri], e)


@wp.kernel
def trace_pixels(row0: int, col0: int, p: TraceParams, gb_position: wp.array2d(dtype=wp.vec3),
                 gb_normal: wp.array2d(dtype=wp.vec3), gb_geo_normal: wp.array2d(dtype=wp.vec3),
                 gb_albedo: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
                 points: wp.array(dtype=wp.vec3), indices: wp.array(dtype=wp.int32),
                 light_dir: wp.array(dtype=wp.vec3), light_cap: wp.array(dtype=wp.vec3),
                 light_radiance: wp.array(dtype=wp.vec3), env: wp.array2d(dtype=wp.vec3),
                 corner_normals: wp.array(dtype=wp.vec3), face_albedo: wp.array(dtype=wp.vec3),
                 gb_plane: wp.array2d(dtype=float),
                 out_ao: wp.array2d(dtype=float), out_shv: wp.array2d(dtype=vec16),
                 out_sht: wp.array2d(dtype=vec16), out_radiance: wp.array2d(dtype=wp.vec3),
                 out_indirect: wp.array2d(dtype=wp.vec3), rec_origin: wp.array2d(dtype=wp.vec3),
                 rec_dir: wp.array3d(dtype=wp.vec3), rec_vis: wp.array3d(dtype=float)):
    r, c0 = wp.tid()
    row = row0 + r
    col = col0 + c0
    x = gb_position[row, col]
    if x[2] >= 0.0:
        out_ao[row, col] = 0.0
        if p.want_shv != 0:
            out_shv[row, col] = vec16()
        out_sht[row, col] = vec16()
        if p.shade != 0:
            out_radiance[row, col] = wp.vec3(0.0)
        if p.indirect != 0:
            out_indirect[row, col] = wp.vec3(0.0)
        return
    n = gb_normal[row, col]
    ng = gb_geo_normal[row, col]
    tri = int(gb_prim[row, col])
    origin = x + ng * (p.eps_rel * triangle_extent(points, indices, tri, x) + p.eps_abs)
    if p.record != 0:
        rec_origin[row, col] = origin
    frame = tangent_frame(n)
    state = wp.rand_init(p.seed, row * p.width + col)
    # the bounce's own stream (offset past every pixel's): the direct term is the same with it on or off
    bstate = wp.rand_init(p.seed, (p.height + row) * p.width + col)
    gathered = wp.vec3(0.0)  # sum_i cos_i Lo(y_i) over the hits y_i

    occ_v = vec16()
    occ_t = vec16()
    cos_sum = float(0.0)
    lit = wp.vec3(0.0)  # sum_i cos_i V_i (sky + env(w_i))
    for i in range(p.rays):
        xi1 = wp.randf(state)
        xi2 = wp.randf(state)
        wl = square_to_uniform_hemisphere(stratum(i, p.grid_a, p.grid_b, xi1, xi2))
        w = frame * wl
        c = wl[2]
        cos_sum += c
        hit = wp.mesh_query_ray_anyhit(p.mesh, origin, w, p.max_t)
        if hit:
            y = sh_basis(w, p.bands)
            if p.want_shv != 0:
                occ_v += y
            occ_t += y * c
            if p.indirect != 0:
                rs = wp.rand_init(int(wp.randi(bstate)), i)
                gathered += bounce(p, origin, w, rs, points, indices, corner_normals, face_albedo, gb_prim,
                                   gb_plane, light_dir, light_cap, light_radiance, env) * c
        elif p.shade != 0:
            lit += env_radiance(p, env, w) * c
        if p.record != 0:
            rec_dir[row, col, i] = w
            rec_vis[row, col, i] = wp.where(hit, 0.0, 1.0)
    inv_cos = 1.0 / wp.max(cos_sum, 1.0e-30)
    if p.want_shv != 0:
        out_shv[row, col] = sh_zonal_rotate(p.open_v, n, p.bands) - occ_v * p.two_pi_over_k
    sht = sh_zonal_rotate(p.open_t, n, p.bands) - occ_t * inv_cos
    out_sht[row, col] = sht
    out_ao[row, col] = wp.clamp(sht[0] * K0_INV, 0.0, 1.0)
    if p.indirect != 0:  # albedo(x) / pi int Lo cos dw, with the self-normalised cosine weights
        out_indirect[row, col] = wp.cw_mul(gb_albedo[row, col], gathered * inv_cos)

    if p.shade != 0:
        e = lit * inv_cos
        for l in range(p.n_lights):
            axis = light_dir[l]
            cap = light_cap[l]  # cos alpha, 1 - cos alpha, sin^2 alpha: from float64, no cancellation
            cos_max = cap[0]
            sin2 = cap[2]
            na = wp.dot(n, axis)
            above = na * na >= sin2 and na > 0.0  # whole cap above the shading horizon
            lframe = tangent_frame(axis)
            acc = float(0.0)
            for j in range(p.light_rays):
                xi1 = wp.randf(state)
                xi2 = wp.randf(state)
                w = lframe * square_to_uniform_cone(stratum(j, p.light_a, p.light_b, xi1, xi2), cos_max)
                c = wp.dot(n, w)
                if c > 0.0:
                    hit = wp.mesh_query_ray_anyhit(p.mesh, origin, w, p.max_t)
                    if above:
                        if hit:
                            acc += c
                    elif not hit:
                        acc += c
            omega_over_m = _TWO_PI * cap[1] / float(p.light_rays)
            integral = acc * omega_over_m  # int_cap V max(0, n.w) dw
            if above:
                integral = _PI * sin2 * na - integral
            e += light_radiance[l] * (wp.max(integral, 0.0) / _PI)
        out_radiance[row, col] = wp.cw_mul(gb_albedo[row, col], e)


# ------------------------------------------------------------------------------------------------
# Camera-space mesh, cached


@dataclass
class CameraMesh:
    mesh: wp.Mesh
    points: wp.array  # (V,) vec3 camera space
    indices: wp.array  # (3F,) int32
    diagonal: float
    # cache key
    device: str
    view: bytes
    src_vertices: object
    src_faces: object
    vertices_np: np.ndarray
    faces_np: np.ndarray


_MESH_CACHE: dict[str, CameraMesh] = {}
_MESH_LOCK = threading.Lock()


def camera_mesh(scene, camera) -> CameraMesh:
    """The scene's triangles in the camera space of ``camera`` as a ``wp.Mesh``; the last one per
    device is cached and reused while the view and the arrays' contents are unchanged."""
    device = scene.vertices.device
    dev = str(device)
    params = raster_params(camera)
    view = np.asarray(camera.view_matrix(), np.float32).tobytes()
    verts_np = scene.vertices.numpy()
    faces_np = scene.faces.numpy()
    with _MESH_LOCK:
        c = _MESH_CACHE.get(dev)
        if c is not None and c.view == view and (
                (c.src_vertices is scene.vertices and c.src_faces is scene.faces) or
                (np.array_equal(c.vertices_np, verts_np) and np.array_equal(c.faces_np, faces_np))):
            return c
        ensure_loaded(__name__, device)
        points = wp.empty(scene.vertices.shape[0], dtype=wp.vec3, device=device)
        wp.launch(transform_points, dim=points.shape[0], inputs=[params.view, scene.vertices, points], device=device)
        indices = wp.array(np.ascontiguousarray(faces_np, np.int32).reshape(-1), dtype=wp.int32, device=device)
        mesh = wp.Mesh(points=points, indices=indices, bvh_constructor="sah")
        p = points.numpy()
        diag = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) if len(p) else 0.0
        c = CameraMesh(mesh=mesh, points=points, indices=indices, diagonal=diag, device=dev, view=view,
                       src_vertices=scene.vertices, src_faces=scene.faces, vertices_np=verts_np.copy(),
                       faces_np=faces_np.copy())
        _MESH_CACHE[dev] = c
        return c


def clear_cache() -> None:
    with _MESH_LOCK:
        _MESH_CACHE.clear()


# ------------------------------------------------------------------------------------------------
# Host side


def _progress_bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="px", unit_scale=True, disable=not enabled, leave=False,
                dynamic_ncols=True)


def tiles_for(shape, rays_per_pixel: int, device) -> list[tuple[int, int, int, int]]:
    """(row0, row1, col0, col1) launches covering the image in row-major order: up to ROWS_PER_BLOCK
    rows (CPU) and about RAYS_PER_LAUNCH rays each."""
    height, width = shape
    is_cpu = wp.get_device(device).is_cpu
    budget = RAYS_PER_LAUNCH_CPU if is_cpu else RAYS_PER_LAUNCH_CUDA
    px = max(1, budget // max(1, rays_per_pixel))  # pixels per launch
    if px >= width:
        rows = max(1, px // width)
        if is_cpu:
            rows = min(rows, ROWS_PER_BLOCK)
        return [(r0, min(r0 + rows, height), 0, width) for r0 in range(0, height, rows)]
    return [(r, r + 1, c0, min(c0 + px, width)) for r in range(height) for c0 in range(0, width, px)]


def _launch_blocks(shape, inputs: list, device, rays_per_pixel: int, progress: bool, desc: str) -> None:
    """Launch ``trace_pixels`` over the tiles, pulled by the pool's workers (all cores on CPU)."""
    is_cpu = wp.get_device(device).is_cpu
    bar = _progress_bar(shape[0] * shape[1], desc, progress)

    def launch(tile: tuple[int, int, int, int]) -> None:
        r0, r1, c0, c1 = tile
        wp.launch(trace_pixels, dim=(r1 - r0, c1 - c0), inputs=[r0, c0, *inputs], device=device)
        if not is_cpu and progress:
            wp.synchronize_device(device)
        bar.update((r1 - r0) * (c1 - c0))

    tiles = tiles_for(shape, rays_per_pixel, device)
    try:  # KeyboardInterrupt in the main thread: the workers finish their launch and quit
        if tile_count(device) > 1:
            run_items(launch, tiles)
        else:
            for tile in tiles:
                launch(tile)
    finally:
        bar.close()


def _lights_camera(frame: Frame, device):
    """Device arrays of the distant lights: camera-space axis, (cos a, 1 - cos a, sin^2 a) computed
    in float64 (1 - cos a and sin^2 a of a small cap lose most digits if formed in float32), radiance;
    plus their count and the world -> camera rotation."""
    lights = tuple(frame.lighting.lights) if frame.lighting is not None else ()
    rot = frame.world_to_camera if frame.world_to_camera is not None else frame.camera.view_rotation()
    rot = np.asarray(rot, np.float64)
    if lights:
        d = np.array([rot @ np.asarray(l.direction, np.float64) for l in lights])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cap = np.array([(l.cos_max, 2.0 * math.sin(0.5 * l.half_angle) ** 2, math.sin(l.half_angle) ** 2)
                        for l in lights])
        rad = np.array([l.radiance for l in lights])
    else:
        d, cap, rad = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 3))
    return (wp.array(d.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(cap.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(rad.astype(np.float32), dtype=wp.vec3, device=device), len(lights), rot)


def _trace(gbuffer: GBuffer, frame: Frame, settings: Settings, shade: bool, record: bool = False):
    device = gbuffer.device
    ensure_loaded(__name__, device)
    if frame.scene is None:
        raise ValueError("ray-traced methods need frame.scene (the DeviceScene)")
    if shade and frame.lighting is None:
        raise ValueError("the reference needs frame.lighting")
    shape = gbuffer.shape
    height, width = shape
    k = int(settings.gt_rays)
    bands = int(settings.bands)
    timings: dict = {}
    want_shv = bool(getattr(frame, "want_shv", True)) or record
    indirect = {"off": 0, "on": 1, "onscreen": 2}[settings.indirect]

    res = OcclusionResult(ao=wp.zeros(shape, dtype=float, device=device), bands=bands,
                          shV=wp.zeros(shape if want_shv else (1, 1), dtype=vec16, device=device),
                          shT=wp.zeros(shape, dtype=vec16, device=device),
                          radiance=wp.zeros(shape, dtype=wp.vec3, device=device) if shade else None,
                          indirect=wp.zeros(shape, dtype=wp.vec3, device=device) if indirect else None)
    rec_shape = (height, width, k) if record else (1, 1, 1)
    if record and height * width * k > MAX_RECORD:
        raise ValueError(f"recording {height * width * k} rays exceeds {MAX_RECORD}")
    rec_origin = wp.zeros(shape if record else (1, 1), dtype=wp.vec3, device=device)
    rec_dir = wp.zeros(rec_shape, dtype=wp.vec3, device=device)
    rec_vis = wp.zeros(rec_shape, dtype=float, device=device)
    if frame.scene.n_triangles == 0:  # nothing covers any pixel: all outputs stay 0
        if not want_shv:
            res.shV = None
        return res, (rec_origin, rec_dir, rec_vis)

    t0 = time.perf_counter()
    cm = camera_mesh(frame.scene, frame.camera)
    timings["bvh"] = time.perf_counter() - t0

    p = TraceParams()
    p.mesh = cm.mesh.id
    p.width = width
    p.seed = int(settings.seed)
    p.rays = k
    p.grid_a, p.grid_b = coarse_grid(k)
    p.bands = bands
    r = float(frame.radius)
    p.max_t = r if math.isfinite(r) else INF_MAX_T
    p.eps_rel = EPS_REL
    p.eps_abs = EPS_ABS * cm.diagonal
    p.two_pi_over_k = 2.0 * math.pi / k
    p.open_v = zonal_vec4(hemisphere_zonal(bands))
    p.open_t = zonal_vec4(clamped_cosine_zonal(bands))
    p.shade = int(shade)
    p.record = int(record)
    p.want_shv = int(want_shv)
    p.sky = wp.vec3(0.0)
    p.has_env = 0
    p.env_w = p.env_h = 1
    p.light_rays = k
    p.light_a, p.light_b = coarse_grid(k)
    l_dir, l_cap, l_rad, n_lights, rot = _lights_camera(frame, device)
    p.n_lights = n_lights if shade else 0
    p.cam_to_world = wp.mat33(*rot.T.astype(np.float32).ravel())
    env = None
    if shade:
        p.sky = wp.vec3(*np.asarray(frame.lighting.sky, np.float32))
        if frame.lighting.environment is not None:
            rgb = np.ascontiguousarray(frame.lighting.environment.rgb, np.float32)
            p.has_env = 1
            p.env_h, p.env_w = rgb.shape[:2]
            env = wp.array(rgb, dtype=wp.vec3, device=device)
    if env is None:
        env = wp.zeros((1, 1), dtype=wp.vec3, device=device)
    radiance = res.radiance if shade else wp.zeros((1, 1), dtype=wp.vec3, device=device)
    _bounce_params(p, indirect, shade, frame, camera_params=raster_params(frame.camera))
    out_indirect = res.indirect if indirect else wp.zeros((1, 1), dtype=wp.vec3, device=device)
    plane = gbuffer.plane if indirect == 2 else wp.zeros((1, 3), dtype=float, device=device)

    inputs = [p, gbuffer.position, gbuffer.sh_normal, gbuffer.geo_normal, gbuffer.albedo, gbuffer.prim_index,
              cm.points, cm.indices, l_dir, l_cap, l_rad, env, frame.scene.corner_normals, frame.scene.face_albedo,
              plane, res.ao, res.shV, res.shT, radiance, out_indirect, rec_origin, rec_dir, rec_vis]
    t0 = time.perf_counter()
    # rays per pixel, at most: the K hemisphere rays and M = K per light; with the bounce, per hit a
    # closest-hit query, the sender's sky ray and (reference) one shadow ray per light
    rays = k * (1 + p.n_lights) + (k * (2 + p.sec_lights) if indirect else 0)
    desc = f"{'reference' if shade else 'gt'}{'+indirect' if indirect else ''} {rays} rays/px"
    _launch_blocks(shape, inputs, device, rays, bool(frame.progress), desc)
    wp.synchronize_device(device)
    timings["trace"] = time.perf_counter() - t0
    res.timings.update(timings)
    if not want_shv:
        res.shV = None  # like sshao: shading needs only shT
    return res, (rec_origin, rec_dir, rec_vis)


def _bounce_params(p: TraceParams, indirect: int, shade: bool, frame: Frame, camera_params) -> None:
    """The bounce's fields of TraceParams: the senders' lighting (reference: the actual lights and
    sky, which p already holds; gt: the frame's camera-space SH lighting) and the camera's
    projection for the on-screen test."""
    p.indirect = indirect
    p.sec_lights = p.n_lights if (indirect and shade) else 0
    nb = int(p.bands) ** 2
    sh_l = np.zeros((3, 16), np.float32)
    if indirect and not shade:
        sh_l[:, :nb] = np.asarray(frame.light_sh, np.float32)[:nb].T
    p.sh_r, p.sh_g, p.sh_b = (vec16(*sh_l[c]) for c in range(3))
    p.height = int(frame.camera.height)
    p.near = float(frame.camera.near)
    p.tan_x, p.tan_y = camera_params.tan_x, camera_params.tan_y
    p.pix_x, p.pix_y = camera_params.pix_x, camera_params.pix_y
    p.depth_tol = ONSCREEN_DEPTH_TOL


def gt(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    """Ray-traced ao / shV / shT (radiance None: the pipeline shades shT with the SH lighting);
    shV is None when frame.want_shv is False; indirect (the bounce lit by the SH lighting) with
    settings.indirect on."""
    return _trace(gbuffer, frame, settings, shade=False)[0]


def reference(gbuffer: GBuffer, frame: Frame, settings: Settings) -> OcclusionResult:
    """Ray-traced exit radiance with the actual (not band-limited) lights, albedo applied, plus the
    ao / shV / shT of ``gt``; with settings.indirect on, indirect lit by the same lights."""
    return _trace(gbuffer, frame, settings, shade=True)[0]


def trace_debug(gbuffer: GBuffer, frame: Frame, settings: Settings, shade: bool = False) -> dict:
    """The same trace, also returning every hemisphere ray (small images only): numpy
    ``origin`` (H, W, 3) camera-space ray origins, ``dirs`` (H, W, K, 3) camera-space directions,
    ``visible`` (H, W, K) 1/0, plus ``ao``, ``shV``, ``shT`` (and ``radiance`` when shade)."""
    res, (o, d, v) = _trace(gbuffer, frame, settings, shade=shade, record=True)
    out = {"origin": o.numpy(), "dirs": d.numpy(), "visible": v.numpy(), "ao": res.ao.numpy(),
           "shV": res.shV.numpy(), "shT": res.shT.numpy(), "result": res}
    if shade:
        out["radiance"] = res.radiance.numpy()
    return out
