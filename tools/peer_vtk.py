"""The rasterizer against VTK rendering the same mesh to a depth buffer (pyvista off screen, Mesa
llvmpipe here), same run: time per frame and depth agreement.

    python tools/peer_vtk.py [--scene stress --width 1280 --height 720]
"""
import argparse
import time

import numpy as np
import warp as wp

from warp_sshao.render.raster import rasterize, resolve_gbuffer, upload_scene
from warp_sshao.runtime.parallel import quiet_warp
from warp_sshao.scene.files import load_scene


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="stress")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    quiet_warp()
    import pyvista as pv

    scene = load_scene(a.scene)
    cam = scene.camera.with_size(a.width, a.height)
    v, f, _, _ = scene.flatten()
    ds = upload_scene(*scene.flatten(), device="cpu")
    rasterize(ds, cam)
    tw = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        vis = rasterize(ds, cam)
        wp.synchronize()
        tw.append(time.perf_counter() - t0)
    depth = resolve_gbuffer(vis, ds).depth.numpy()

    mesh = pv.PolyData(v.astype(np.float32), np.hstack([np.full((len(f), 1), 3), f]).astype(np.int64))
    pl = pv.Plotter(off_screen=True, window_size=(a.width, a.height))
    pl.add_mesh(mesh, color="white", lighting=False)
    pl.camera.position, pl.camera.focal_point, pl.camera.up = cam.eye, cam.target, cam.up
    pl.camera.view_angle = cam.fov_y_deg
    pl.camera.clipping_range = (cam.near, cam.far)
    pl.show(auto_close=False)
    tv = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        pl.render()
        zb = pl.get_image_depth(fill_value=np.nan)  # negative camera-space z, nan on background
        tv.append(time.perf_counter() - t0)
    pl.close()
    vtk_depth = -np.asarray(zb)
    both = (depth > 0) & np.isfinite(vtk_depth)
    rel = np.abs(vtk_depth[both] - depth[both]) / depth[both]
    cov = np.mean((depth > 0) == np.isfinite(vtk_depth))
    print(f"{a.scene} ({len(f)} triangles) {a.width}x{a.height}: warp_sshao rasterize {np.median(tw) * 1e3:.1f} ms, "
          f"VTK render + depth read {np.median(tv) * 1e3:.1f} ms: VTK / warp_sshao = {np.median(tv) / np.median(tw):.2f}; "
          f"coverage agreement {cov:.4f}, median relative depth difference {np.median(rel):.2e} (VTK's 24-bit z-buffer)")


if __name__ == "__main__":
    main()
