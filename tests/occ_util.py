"""Tiny scenes built with numpy and run through the stages directly (no scene files)."""
from __future__ import annotations

import numpy as np

from warp_sshao.render.occlusion import Frame
from warp_sshao.render.raster import rasterize, resolve_gbuffer, upload_scene
from warp_sshao.scene.camera import Camera


def quad_grid(origin, u, v, n):
    """n x n grid of a parallelogram origin + a u + b v, a, b in [0, 1]: (vertices, faces)."""
    t = np.linspace(0, 1, n + 1)
    a, b = np.meshgrid(t, t)
    verts = np.asarray(origin) + a.ravel()[:, None] * np.asarray(u) + b.ravel()[:, None] * np.asarray(v)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    p, q, r, s = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return verts, np.concatenate([np.stack([p, q, r], 1), np.stack([q, s, r], 1)])


def merge(parts):
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32)


def flat_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.repeat(n[:, None, :], 3, axis=1).astype(np.float32)


def corner_scene(size=2.0, n=8):
    """Floor y = 0 and walls x = 0, z = 0 spanning the positive octant (an inside corner)."""
    return merge([quad_grid((0, 0, 0), (size, 0, 0), (0, 0, size), n),
                  quad_grid((0, 0, 0), (0, size, 0), (0, 0, size), n),
                  quad_grid((0, 0, 0), (size, 0, 0), (0, size, 0), n)])


def plane_scene(size=10.0, n=4):
    return merge([quad_grid((-size, 0, -size), (2 * size, 0, 0), (0, 0, 2 * size), n)])


def gbuffer_for(v, f, camera, normals=None, albedo=0.8):
    normals = flat_normals(v, f) if normals is None else normals
    ds = upload_scene(v, f, normals, np.full((len(f), 3), albedo, np.float32), device="cpu")
    return resolve_gbuffer(rasterize(ds, camera), ds), ds


def frame_for(camera, radius, light_sh=None, bands=3, ds=None, lighting=None):
    light_sh = np.zeros((bands * bands, 3)) if light_sh is None else light_sh
    return Frame(camera=camera, radius=radius, light_sh=light_sh, scene=ds, lighting=lighting,
                 world_to_camera=camera.view_rotation())


CORNER_CAMERA = Camera(eye=(2.2, 1.8, 2.2), target=(0.25, 0.1, 0.25), fov_y_deg=50, width=64, height=64)
