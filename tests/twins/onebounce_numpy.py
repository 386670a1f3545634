"""Independent twins of the ray-traced one-bounce truth (``raytraced`` with ``Settings.indirect``),
written without Warp, for the tests:

* ``rectangle_two_bounce``: deterministic quadrature of direct + one bounce under a constant sky
  with R infinite, for scenes of unoccluded Lambertian rectangles (e.g. a floor beside a wall): a
  point's sky light is 1 minus its form factors to the rectangles it faces (Lambert's contour formula
  for a point and a polygon, exact), and the bounce integrates, by Gauss-Legendre quadrature over each
  other rectangle, albedo * Lo(y) cos_x cos_y / (pi r^2) dA, Lo(y) = albedo(y) * (1 - its form factors).
  Valid where no rectangle shadows another's view of a third (two rectangles, or three meeting in a
  corner seen from inside).
* ``one_bounce_mc``: Monte Carlo of the R-bounded definition under a constant sky on any triangle mesh,
  traced with trimesh's ray caster (Embree through embreex): primary hits from the camera's pixel-centre
  rays, cosine-distributed rays at x, one cosine-distributed sky ray at each sender within R, surfaces
  two-sided with flat (geometric) normals.
"""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector


# --- quadrature ----------------------------------------------------------------------------------
def polygon_form_factor(x: np.ndarray, n: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Form factor from the differential areas at points x (P, 3) with normals n (P, 3) to the polygon
    poly (V, 3), assumed wholly above each point's tangent plane: (1 / 2 pi) |sum_i gamma_i n . u_i|,
    u_i the unit normal of the plane through x and edge i, gamma_i the edge's angle seen from x."""
    r = poly[None, :, :] - x[:, None, :]
    r /= np.linalg.norm(r, axis=2, keepdims=True)
    r2 = np.roll(r, -1, axis=1)
    c = np.cross(r, r2)
    s = np.linalg.norm(c, axis=2)
    gamma = np.arctan2(s, np.einsum("pvk,pvk->pv", r, r2))
    u = c / np.maximum(s, 1e-300)[..., None]
    return np.abs(np.einsum("pvk,pk,pv->p", u, n, gamma)) / (2.0 * np.pi)


class Rectangle:
    """corner + s u + t v for s, t in [0, 1], lit on the side `normal` (unit)."""

    def __init__(self, corner, u, v, normal, albedo: float):
        self.corner, self.u, self.v = (np.asarray(a, np.float64) for a in (corner, u, v))
        self.normal = np.asarray(normal, np.float64)
        self.albedo = float(albedo)
        self.poly = np.array([self.corner, self.corner + self.u, self.corner + self.u + self.v, self.corner + self.v])

    def quadrature(self, order: int) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Legendre points (order^2, 3) and area weights."""
        g, w = np.polynomial.legendre.leggauss(order)
        g, w = 0.5 * (g + 1.0), 0.5 * w
        s, t = np.meshgrid(g, g, indexing="ij")
        pts = self.corner + s.reshape(-1, 1) * self.u + t.reshape(-1, 1) * self.v
        area = np.linalg.norm(np.cross(self.u, self.v))
        return pts, np.outer(w, w).reshape(-1) * area


def _facing(points: np.ndarray, normal: np.ndarray, rect: Rectangle) -> bool:
    """rect lies above the tangent planes of points (normal) and faces them."""
    above = (rect.poly[None] - points[:, None]) @ normal
    return bool(np.all(above >= -1e-4)) and bool(np.all((points - rect.corner) @ rect.normal >= -1e-4))


def sky_light(points: np.ndarray, normal: np.ndarray, rects: list[Rectangle], skip: Rectangle | None = None) -> np.ndarray:
    """Cosine-weighted fraction of the upper hemisphere that sees the sky: 1 - sum of form factors."""
    n = np.broadcast_to(normal, points.shape)
    f = np.zeros(len(points))
    for r in rects:
        if r is not skip and _facing(points, normal, r):
            f += polygon_form_factor(points, n, r.poly)
    return 1.0 - f


def rectangle_two_bounce(points: np.ndarray, on: Rectangle, rects: list[Rectangle], order: int = 96):
    """(direct, indirect) at points (P, 3) on rectangle `on`, sky radiance 1, R infinite."""
    direct = on.albedo * sky_light(points, on.normal, rects, skip=on)
    indirect = np.zeros(len(points))
    for r in rects:
        if r is on or not _facing(points, on.normal, r):
            continue
        y, wts = r.quadrature(order)
        lo = r.albedo * sky_light(y, r.normal, rects, skip=r)
        d = y[None] - points[:, None]  # (P, Q, 3)
        r2 = np.einsum("pqk,pqk->pq", d, d)
        cos_x = np.maximum(d @ on.normal, 0.0)
        cos_y = np.maximum(-(d @ r.normal), 0.0)
        indirect += on.albedo * np.einsum("pq,q,q->p", cos_x * cos_y / (np.pi * r2 * r2), lo, wts)
    return direct, indirect


# --- Monte Carlo with Embree ------------------------------------------------------------------------
def _frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t = np.cross(n, a)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return t, np.cross(n, t)


def cosine_dirs(n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One cosine-distributed direction about each unit normal n (P, 3)."""
    u1, u2 = rng.random(len(n)), rng.random(len(n))
    r, phi = np.sqrt(u1), 2.0 * np.pi * u2
    t, b = _frames(n)
    return (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * b + np.sqrt(1.0 - u1)[:, None] * n


def _closest(caster, o, d, radius):
    """Closest hit within radius per ray: (hit mask, triangle, distance)."""
    hit = np.zeros(len(o), bool)
    tri = np.zeros(len(o), np.int64)
    dist = np.full(len(o), np.inf)
    idx, ray, loc = caster.intersects_id(o, d, multiple_hits=False, return_locations=True)
    if len(ray):
        t = np.einsum("ik,ik->i", loc - o[ray], d[ray])
        ok = (t > 0) & (t < radius)
        hit[ray[ok]], tri[ray[ok]], dist[ray[ok]] = True, idx[ok], t[ok]
    return hit, tri, dist


def one_bounce_mc(vertices, faces, face_albedo, camera, radius: float, rays: int, seed: int = 0):
    """(direct, indirect) (H, W, 3) of the R-bounded one-bounce definition under a constant sky of
    radiance 1, `rays` cosine-distributed rays per pixel."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    alb = np.asarray(face_albedo, np.float64)
    mesh = trimesh.Trimesh(v, f, process=False)
    caster = RayMeshIntersector(mesh)
    rng = np.random.default_rng(seed)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    scale = float(np.abs(v).max())
    eps = 1e-5 * max(scale, 1e-6)
    radius = min(radius, 1e30)

    rot = camera.view_rotation()
    eye = np.asarray(camera.eye, np.float64)
    cam_dirs = camera.pixel_rays().reshape(-1, 3) @ rot
    cam_dirs /= np.linalg.norm(cam_dirs, axis=1, keepdims=True)
    hit, tri, dist = _closest(caster, np.repeat(eye[None], len(cam_dirs), 0), cam_dirs, np.inf)
    px = np.nonzero(hit)[0]
    x = eye + cam_dirs[px] * dist[px, None]
    n = fn[tri[px]] * np.where(fn[tri[px]] @ eye - np.einsum("ik,ik->i", fn[tri[px]], x) > 0, 1.0, -1.0)[:, None]
    ax = alb[tri[px]]

    direct = np.zeros((len(px), 3))
    indirect = np.zeros((len(px), 3))
    for _ in range(rays):
        o = x + eps * n
        w = cosine_dirs(n, rng)
        h1, t1, d1 = _closest(caster, o, w, radius)
        direct += ax * (~h1)[:, None]
        lo = np.zeros((len(px), 3))
        k = np.nonzero(h1)[0]
        if len(k):
            y = o[k] + w[k] * d1[k, None]
            ny = fn[t1[k]] * np.where(np.einsum("ik,ik->i", fn[t1[k]], w[k]) < 0, 1.0, -1.0)[:, None]
            w2 = cosine_dirs(ny, rng)
            h2, _, _ = _closest(caster, y + eps * ny, w2, radius)
            lo[k] = alb[t1[k]] * (~h2)[:, None]
        indirect += ax * lo
    shape = (camera.height * camera.width, 3)
    out_d, out_i = np.zeros(shape), np.zeros(shape)
    out_d[px], out_i[px] = direct / rays, indirect / rays
    return out_d.reshape(camera.height, camera.width, 3), out_i.reshape(camera.height, camera.width, 3)
