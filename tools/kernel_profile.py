"""Where a CPU sampling kernel spends its time: `perf record` (cpu-clock samples) of one estimator's
kernel as `bench` runs it (the fused frame for the SSSHO ones) on one thread, the samples mapped onto
the kernel's machine code in Warp's cache, summed per loop (``tools/kernel_asm.py``'s loops: the
innermost one holding each sample).

    python tools/kernel_profile.py {ssao,sshao,sshao_horizon,sshao_bitmask,gtao,vbao} [--lanes 16]
        [--width 640 --height 360] [--seconds 10] [--steps K]

Needs perf (perf_event_paranoid <= 2 for one's own process) and objdump.
"""
import argparse
import ctypes
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from kernel_asm import function_lines  # noqa: E402


def forward_addresses(kernel) -> list[int]:
    """The JIT address of the kernel's forward function in each loaded copy of its module."""
    out = []
    for exec_ in kernel.module.execs.values():
        if exec_ is not None and exec_.device.is_cpu:
            out.append(ctypes.cast(exec_.get_kernel_hooks(kernel).forward, ctypes.c_void_p).value)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("method", choices=("ssao", "sshao", "sshao_horizon", "sshao_bitmask", "gtao", "vbao"))
    ap.add_argument("--lanes", type=int, default=16)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--steps", type=int, default=None, help="a slice walk's steps (default: its own)")
    a = ap.parse_args()

    import importlib

    from warp_sshao.render.filtering import lowpass_vector
    from warp_sshao.render.occlusion import METHODS, Frame
    from warp_sshao.render.pipeline import camera_light_sh, render_gbuffer, scene_radius
    from warp_sshao.render.raster import upload_scene
    from warp_sshao.runtime import parallel
    from warp_sshao.scene.files import load_scene
    from warp_sshao.settings import Settings

    parallel.quiet_warp()
    wp.init()
    parallel.set_threads(1)
    parallel.CPU_LANES = a.lanes
    method, _, visibility = a.method.partition("_")
    settings = Settings(samples=16, method=method, visibility=visibility or "points")
    if a.steps:
        settings = settings.with_(steps=a.steps)
    scene = load_scene("figure1")
    cam = scene.camera.with_size(a.width, a.height)
    ds = upload_scene(*scene.flatten(), device="cpu")
    light_sh = camera_light_sh(scene.lighting, cam, settings.bands)
    g_l = lowpass_vector(settings.bands, math.radians(settings.lowpass_sigma_deg))
    frame = Frame(camera=cam, radius=scene_radius(scene, settings), light_sh=light_sh, scene=ds,
                  lighting=scene.lighting, world_to_camera=cam.view_rotation(), want_shv=False,
                  fused_light=light_sh * np.array(g_l)[: settings.bands ** 2, None])
    g = render_gbuffer(ds, cam)
    run = lambda: METHODS[method](g, frame, settings)  # noqa: E731
    run()
    if a.method in ("ssao", "sshao"):
        kernels = importlib.import_module(f"warp_sshao.render.occlusion.{method}").samplers(a.lanes)
        kernel = kernels if isinstance(kernels, wp.Kernel) else kernels[settings.bands, False, True]
    else:  # a slice walk: the fused SSSHO frame, or gtao / vbao's ao
        from warp_sshao.render.occlusion import horizon

        ao_only = method in ("gtao", "vbao")
        kernel = horizon.sampler(a.lanes, a.method in ("sshao_bitmask", "vbao"), 1 if ao_only else settings.bands, 0,
                                 not ao_only, ao_only)
    obj = next(e for e in kernel.module.execs.values() if e is not None and e.device.is_cpu).binary_path
    lines = function_lines(obj, kernel.key)
    sym0 = lines[0][0]

    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        perf = subprocess.Popen(["perf", "record", "-q", "-e", "cpu-clock", "-F", "4000", "-p",
                                 str(os.getpid()), "-o", data], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        time.sleep(1.0)
        t0 = time.perf_counter()
        reps = 0
        while time.perf_counter() - t0 < a.seconds:
            run()
            reps += 1
        perf.terminate()
        perf.wait()
        ips = subprocess.run(["perf", "script", "-F", "ip", "-i", data], capture_output=True, text=True).stdout.split()
    end = lines[-1][0]
    raw = [int(x, 16) for x in ips]
    # the copy of the module the launches ran: the one whose function holds the most samples
    base = max(forward_addresses(kernel), key=lambda b: sum(b <= x <= b + end - sym0 for x in raw))
    offs = [x - base + sym0 for x in raw]
    inside = [o for o in offs if sym0 <= o <= end]
    print(f"{a.method} {a.lanes} lanes {a.width}x{a.height}: {reps} runs, {len(offs)} samples, "
          f"{len(inside)} in {kernel.key} ({100.0 * len(inside) / max(1, len(offs)):.0f}%)")
    # loops (backward branches), innermost first: each sample counts for the smallest loop holding it
    addr = [x for x, _ in lines]
    loops = []
    for k, (x, ins) in enumerate(lines):
        parts = ins.split()
        if parts and parts[0].startswith("j") and len(parts) > 1:
            try:
                target = int(parts[1], 16)
            except ValueError:
                continue
            if target <= x and target in addr:
                loops.append((target, x))
    counts = {}
    for o in inside:
        holding = [lp for lp in loops if lp[0] <= o <= lp[1]]
        key = min(holding, key=lambda lp: lp[1] - lp[0]) if holding else None
        counts[key] = counts.get(key, 0) + 1
    for key, c in sorted(counts.items(), key=lambda kv: -kv[1]):
        span = None if key is None else addr.index(key[1]) - addr.index(key[0]) + 1
        where = "outside any loop" if key is None else f"loop {key[0]:#x}-{key[1]:#x} ({span} instructions)"
        print(f"  {100.0 * c / len(inside):5.1f}%  {where}")


if __name__ == "__main__":
    main()
