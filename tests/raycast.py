"""Independent reference for the rasterizer: trimesh's ray caster (Embree through embreex where
installed) shooting the docs/conventions.md pixel-centre rays."""
from __future__ import annotations

import numpy as np
import trimesh


def raycast_camera(vertices, faces, camera):
    """Per pixel (height, width): triangle index (-1 where no hit) and camera-space depth."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    rot = camera.view_rotation()
    dirs = camera.pixel_rays().reshape(-1, 3) @ rot  # camera -> world (rot is orthonormal)
    origins = np.repeat(np.asarray(camera.eye, np.float64)[None], len(dirs), 0)
    prim = -np.ones(len(dirs), np.int64)
    depth = np.zeros(len(dirs))
    loc, ray_idx, tri_idx = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    if len(ray_idx):
        d = (loc - origins[ray_idx]) @ (-rot[2])  # camera-space depth = distance along forward
        ok = (d >= camera.near) & (d <= camera.far)
        ray_idx, tri_idx, d = ray_idx[ok], tri_idx[ok], d[ok]
        order = np.lexsort((tri_idx, d, ray_idx))  # nearest hit per ray, lower id on ties
        ray_idx, tri_idx, d = ray_idx[order], tri_idx[order], d[order]
        first = np.ones(len(ray_idx), bool)
        first[1:] = ray_idx[1:] != ray_idx[:-1]
        prim[ray_idx[first]] = tri_idx[first]
        depth[ray_idx[first]] = d[first]
    shape = (camera.height, camera.width)
    return prim.reshape(shape), depth.reshape(shape)


def compare_with_raycast(gbuffer_np, vertices, faces, camera):
    """Agreement figures: triangle agreement over covered pixels, coverage agreement, and the max
    relative depth error where the triangle agrees."""
    ref_prim, ref_depth = raycast_camera(vertices, faces, camera)
    prim = gbuffer_np["prim_index"]
    covered = (ref_prim >= 0) | (prim >= 0)
    tri_agree = np.mean(ref_prim[covered] == prim[covered]) if covered.any() else 1.0
    cov_agree = np.mean((ref_prim >= 0) == (prim >= 0))
    same = (ref_prim >= 0) & (ref_prim == prim)
    depth_err = np.max(np.abs(gbuffer_np["depth"][same] - ref_depth[same]) / ref_depth[same]) if same.any() else 0.0
    return tri_agree, cov_agree, depth_err
