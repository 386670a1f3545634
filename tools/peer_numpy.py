"""SSSHO sampling: the Warp kernel against the vectorised numpy twin of the same algorithm, same run.

    python tools/peer_numpy.py [--width 1280 --height 720 --samples 16 --bands 3]
"""
import argparse
import os
import sys
import time

import numpy as np
import warp as wp

from warp_sshao.render.occlusion import Frame
from warp_sshao.render.occlusion.sshao import sshao
from warp_sshao.render.pipeline import render_gbuffer, scene_radius
from warp_sshao.runtime.parallel import quiet_warp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from twins.sshao_numpy import sshao_numpy  # noqa: E402  (the test twin)

from warp_sshao.render.raster import upload_scene
from warp_sshao.sampling import interleaved_pattern
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="figure1")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--bands", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    quiet_warp()
    scene = load_scene(a.scene)
    cam = scene.camera.with_size(a.width, a.height)
    radius = scene_radius(scene, Settings())
    g = render_gbuffer(upload_scene(*scene.flatten(), device="cpu"), cam)
    s = Settings(samples=a.samples, bands=a.bands)
    frame = Frame(camera=cam, radius=radius, light_sh=np.zeros((a.bands ** 2, 3)), want_shv=True)
    sshao(g, frame, s)  # compile
    tw = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        res = sshao(g, frame, s)
        wp.synchronize()
        tw.append(time.perf_counter() - t0)
    gb = g.numpy()
    t0 = time.perf_counter()
    _, _, sht = sshao_numpy(gb["position"], gb["sh_normal"], gb["geo_normal"], cam, radius,
                            interleaved_pattern(a.samples, s.seed), a.samples, a.bands)
    tn = time.perf_counter() - t0
    nb = a.bands ** 2
    agree = np.mean(np.abs(res.shT.numpy()[..., :nb] - sht).max(axis=-1) < 1e-4)
    print(f"{a.scene} {a.width}x{a.height}, {a.samples} samples, {a.bands} bands: Warp kernel (shV+shT) "
          f"{np.median(tw) * 1e3:.1f} ms (median of {a.repeat}), numpy twin {tn * 1e3:.1f} ms: "
          f"numpy / Warp = {tn / np.median(tw):.1f}x; pixels agreeing to 1e-4: {agree:.4f}")


if __name__ == "__main__":
    main()
