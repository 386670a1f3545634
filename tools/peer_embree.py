"""Ground-truth tracer against Embree (embreex) on the same rays, same run.

    python tools/peer_embree.py [--width 320 --height 240 --rays 64]
"""
import argparse

import numpy as np

from warp_sshao.render.pipeline import render_gbuffer, scene_radius
from warp_sshao.render.raster import upload_scene
from warp_sshao.runtime.parallel import quiet_warp, tile_count
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings
from warp_sshao.study.peers import camera_space_triangles, embree_trace, hemisphere_rays, warp_trace


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="figure1")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--rays", type=int, default=64)
    a = ap.parse_args()
    quiet_warp()
    scene = load_scene(a.scene)
    cam = scene.camera.with_size(a.width, a.height)
    ds = upload_scene(*scene.flatten(), device="cpu")
    g = render_gbuffer(ds, cam)
    radius = scene_radius(scene, Settings())
    v, f = camera_space_triangles(ds, cam)
    o, d = hemisphere_rays(g, a.rays, seed=0)
    hw, tw = warp_trace(v, f, o, d, radius)
    r = embree_trace(v, f, o, d, radius)
    print(f"{len(o)} rays, R={radius}: Warp mesh_query_ray ({tile_count('cpu')} threads) {len(o) / tw / 1e6:.2f} M rays/s")
    if r is None:
        print("embreex not installed")
        return
    he, te = r
    print(f"Embree (embreex) {len(o) / te / 1e6:.2f} M rays/s; Warp / Embree rate = {te / tw:.2f}; "
          f"hit agreement {np.mean(hw == he):.5f}")


if __name__ == "__main__":
    main()
