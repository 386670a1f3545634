"""The temporal blend's memory floor: a kernel that reads what the blend reads at its own pixel and
writes what it writes, with no taps, no window and no arithmetic, timed beside the blend stage and
the whole frame (``bench``'s fused SSSHO frame with a still-camera history) in one process.

    python tools/blend_floor.py [--scene figure1] [--width 1280 --height 720] [--visibility bitmask]
        [--threads N] [--repeat 15]

What no separate blend pass can beat: the frame's budget for temporal accumulation (10%) is compared
with this floor in docs/performance.md.
"""
import argparse
import time

import numpy as np
import warp as wp

from warp_sshao.render.raster import upload_scene
from warp_sshao.render.temporal import History
from warp_sshao.runtime import parallel
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings
from warp_sshao.study.bench import engine_frame

LANES = 16  # pixels a thread, as the blend's CPU lanes


@wp.kernel
def touch_blend_buffers(cur: wp.array2d(dtype=wp.vec4), position: wp.array2d(dtype=wp.vec3),
                        normal: wp.array2d(dtype=wp.vec3), prim: wp.array2d(dtype=wp.int32),
                        hist: wp.array2d(dtype=wp.vec4), hist_position: wp.array2d(dtype=wp.vec3),
                        hist_normal: wp.array2d(dtype=wp.vec3), hist_count: wp.array2d(dtype=float),
                        out: wp.array2d(dtype=wp.vec4), out_count: wp.array2d(dtype=float),
                        out_motion: wp.array2d(dtype=wp.vec2), out_rgb: wp.array2d(dtype=wp.vec3),
                        out_ao: wp.array2d(dtype=float)):
    i, group = wp.tid()
    for k in range(LANES):
        j = group * LANES + k
        c = cur[i, j]
        s = wp.dot(position[i, j], hist_normal[i, j]) + wp.dot(normal[i, j], hist_position[i, j]) \
            + hist_count[i, j] + float(prim[i, j])
        out[i, j] = c + hist[i, j] * s  # every read feeds a write, so none is dropped
        out_count[i, j] = s
        out_motion[i, j] = wp.vec2(s, c[0])
        out_rgb[i, j] = wp.vec3(c[0], c[1], s)
        out_ao[i, j] = c[3]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="figure1")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--visibility", default="bitmask", choices=("points", "horizon", "bitmask"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    parallel.quiet_warp()
    wp.init()
    parallel.set_threads(args.threads)
    h, w = args.height, args.width - args.width % LANES
    rng = np.random.default_rng(0)

    def filled(dtype, n):
        return wp.array(rng.random((h, w, n) if n > 1 else (h, w)).astype(np.float32), dtype=dtype)

    inputs = [filled(wp.vec4, 4), filled(wp.vec3, 3), filled(wp.vec3, 3), wp.zeros((h, w), dtype=wp.int32),
              filled(wp.vec4, 4), filled(wp.vec3, 3), filled(wp.vec3, 3), filled(float, 1)]
    outputs = [wp.empty((h, w), dtype=d) for d in (wp.vec4, float, wp.vec2, wp.vec3, float)]

    def floor_pass():
        wp.launch(touch_blend_buffers, (h, w // LANES), inputs=inputs + outputs)
        wp.synchronize()

    scene = load_scene(args.scene)
    cam = scene.camera.with_size(args.width, args.height)
    ds = upload_scene(*scene.flatten(), device="cpu")
    history = History()
    history.prime(0.0, cam)
    frame = engine_frame(scene, Settings(visibility=args.visibility), cam, "cpu", ds, history)
    for _ in range(2):
        floor_pass()
        frame()
    floors, blends, frames = [], [], []
    for _ in range(args.repeat):  # alternated, so that both see the same machine state
        t0 = time.perf_counter()
        floor_pass()
        floors.append(time.perf_counter() - t0)
        timings = frame().timings
        blends.append(timings["temporal"])
        frames.append(sum(timings.values()) - timings["temporal"])
    ms = {k: 1000 * float(np.median(v)) for k, v in (("floor", floors), ("blend", blends), ("frame", frames))}
    print(f"{args.scene} {args.width}x{args.height}, sshao {args.visibility}, {parallel.device_isa('cpu')}, "
          f"{parallel.tile_count('cpu')} threads, median of {args.repeat}: frame without the blend "
          f"{ms['frame']:.2f} ms, blend {ms['blend']:.2f} ms ({ms['blend'] / ms['frame']:.1%}), "
          f"touch floor {ms['floor']:.2f} ms ({ms['floor'] / ms['frame']:.1%})")


if __name__ == "__main__":
    main()
