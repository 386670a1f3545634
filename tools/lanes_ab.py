"""Lane counts A/B on this CPU: the sampling kernels (and, with --frames, whole frames) built for
each lane count, timed in turn within every repetition, so that the ratios come from the same
machine state. Prints per lane count the median times and the median of the per-repetition ratios
SSSHO / SSAO (and frame sshao / frame ssao).

    python tools/lanes_ab.py [--lanes 8,16] [--width 1280 --height 720] [--repeat 15] [--threads 1] [--frames]
"""
import argparse
import math
import time

import numpy as np
import warp as wp

from warp_sshao.render.filtering import lowpass_vector
from warp_sshao.render.occlusion import METHODS, Frame
from warp_sshao.render.pipeline import camera_light_sh, render, render_gbuffer, scene_radius
from warp_sshao.render.raster import upload_scene
from warp_sshao.runtime import parallel
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="figure1")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--lanes", default="8,16")
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", action="store_true", help="also time whole frames (ssao, sshao)")
    a = ap.parse_args()
    parallel.quiet_warp()
    wp.init()
    parallel.set_threads(a.threads)
    lanes = [int(x) for x in a.lanes.split(",")]
    settings = Settings(samples=a.samples)
    scene = load_scene(a.scene)
    cam = scene.camera.with_size(a.width, a.height)
    ds = upload_scene(*scene.flatten(), device="cpu")
    radius = scene_radius(scene, settings)
    light_sh = camera_light_sh(scene.lighting, cam, settings.bands)
    nb = settings.bands ** 2
    g_l = lowpass_vector(settings.bands, math.radians(settings.lowpass_sigma_deg))
    frame = Frame(camera=cam, radius=radius, light_sh=light_sh, scene=ds, lighting=scene.lighting,
                  world_to_camera=cam.view_rotation(), want_shv=False,
                  fused_light=light_sh * np.array(g_l)[:nb, None])
    g = render_gbuffer(ds, cam)
    jobs = {"ssao": lambda: METHODS["ssao"](g, frame, settings), "sshao": lambda: METHODS["sshao"](g, frame, settings)}
    if a.frames:
        for m in ("ssao", "sshao"):
            jobs["frame_" + m] = (lambda m=m: render(scene, settings.with_(method=m), cam, device="cpu", dscene=ds,
                                                     want_sh=False))
    times = {(n, k): [] for n in lanes for k in jobs}
    for n in lanes:  # compile and warm up
        parallel.CPU_LANES = n
        for fn in jobs.values():
            fn()
    for _ in range(a.repeat):
        for n in lanes:
            parallel.CPU_LANES = n
            for k, fn in jobs.items():
                t0 = time.perf_counter()
                fn()
                times[n, k].append(time.perf_counter() - t0)
    print(f"{a.scene} {a.width}x{a.height}, {a.samples} samples, {a.threads} thread(s), isa {parallel.HOST_ISA}, "
          f"median of {a.repeat} interleaved repetitions")
    for n in lanes:
        t = {k: np.array(times[n, k]) * 1e3 for k in jobs}
        line = f"lanes {n:>2}: " + "  ".join(f"{k} {np.median(v):7.2f} ms" for k, v in t.items())
        line += f"  sshao/ssao {np.median(t['sshao'] / t['ssao']):.3f}"
        if a.frames:
            line += f"  frame sshao/ssao {np.median(t['frame_sshao'] / t['frame_ssao']):.3f}"
        print(line)
    if len(lanes) > 1:
        b = lanes[0]
        for n in lanes[1:]:
            print(f"lanes {n} over lanes {b}: " + "  ".join(
                f"{k} {np.median(np.array(times[n, k]) / np.array(times[b, k])):.3f}" for k in jobs))


if __name__ == "__main__":
    main()
