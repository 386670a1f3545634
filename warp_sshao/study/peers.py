"""Peer comparisons on identical inputs: Warp's BVH ray queries against Embree (embreex) on the same
rays. Used by ``bench`` and ``tools/peer_embree.py``."""
from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from ..runtime.parallel import ensure_loaded, run_tiles

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


@wp.kernel
def trace_rays(first: int, mesh: wp.uint64, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
               max_t: float, out_hit: wp.array(dtype=wp.int32)):
    i = first + wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], dirs[i], max_t)
    out_hit[i] = wp.where(q.result, 1, 0)


def camera_space_triangles(dscene, camera) -> tuple[np.ndarray, np.ndarray]:
    v = dscene.vertices.numpy().astype(np.float64)
    m = camera.view_matrix()
    return (v @ m[:3, :3].T + m[:3, 3]).astype(np.float32), dscene.faces.numpy().astype(np.int32)


def hemisphere_rays(gbuffer, rays_per_pixel: int, seed: int, offset: float = 1e-4):
    """Origins (offset along the geometric normal) and uniform hemisphere directions around the
    shading normal, rays_per_pixel per covered pixel, camera space, float32."""
    g = gbuffer.numpy()
    cov = g["coverage"] > 0
    pos, n, ng = g["position"][cov], g["sh_normal"][cov], g["geo_normal"][cov]
    rng = np.random.default_rng(seed)
    k = rays_per_pixel
    u = rng.random((len(pos), k, 2))
    z = 1.0 - u[..., 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * math.pi * u[..., 1]
    local = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    # orthonormal frame per pixel (Duff et al. 2017)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    dirs = local[..., 0:1] * t[:, None] + local[..., 1:2] * bt[:, None] + local[..., 2:3] * n[:, None]
    depth = np.maximum(-pos[:, 2], 1.0)
    origins = pos + ng * (offset * depth)[:, None]
    origins = np.repeat(origins[:, None], k, axis=1)
    return origins.reshape(-1, 3).astype(np.float32), dirs.reshape(-1, 3).astype(np.float32)


def warp_trace(vertices, faces, origins, dirs, max_t: float, device=None) -> tuple[np.ndarray, float]:
    """Hit flags and seconds (BVH build excluded, median of 3) of Warp's mesh_query_ray."""
    ensure_loaded(__name__, device)
    mesh = wp.Mesh(points=wp.array(vertices, dtype=wp.vec3, device=device),
                   indices=wp.array(faces.ravel(), dtype=wp.int32, device=device))
    o = wp.array(origins, dtype=wp.vec3, device=device)
    d = wp.array(dirs, dtype=wp.vec3, device=device)
    hit = wp.zeros(len(origins), dtype=wp.int32, device=device)

    def work(_k, b, e):
        wp.launch(trace_rays, dim=e - b, inputs=[b, mesh.id, o, d, float(max_t), hit], device=device)

    times = []
    for _ in range(4):
        t0 = time.perf_counter()
        run_tiles(work, len(origins), device)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return hit.numpy().astype(bool), float(np.median(times[1:]))


def embree_trace(vertices, faces, origins, dirs, max_t: float) -> tuple[np.ndarray, float] | None:
    """Hit flags and seconds (median of 3) of Embree through embreex; None if it is not installed."""
    try:
        from embreex import mesh_construction, rtcore_scene
    except ImportError:
        return None
    scene = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(scene, vertices[faces].astype(np.float32))
    dists = np.full(len(origins), min(max_t, 3.0e38), np.float32)
    times, ids = [], None
    for _ in range(4):
        t0 = time.perf_counter()
        ids = scene.run(origins, dirs, dists=dists)
        times.append(time.perf_counter() - t0)
    return np.asarray(ids) >= 0, float(np.median(times[1:]))


def embree_rate_on_gbuffer(gbuffer, frame, settings, dscene) -> float | None:
    """Embree's rate (M rays/s) on the ground-truth workload's ray count, shape and radius."""
    v, f = camera_space_triangles(dscene, frame.camera)
    o, d = hemisphere_rays(gbuffer, min(settings.gt_rays, 64), settings.seed)
    r = embree_trace(v, f, o, d, frame.radius if math.isfinite(frame.radius) else 3.0e38)
    return None if r is None else len(o) / r[1] / 1e6
