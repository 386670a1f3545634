"""``warp-sshao bench``: median time of every stage after warm-up (compilation excluded), the ratios
that matter, printed as a table and written as JSON. Benchmarks are commands, never timed tests."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path


def add_arguments(p, cli) -> None:
    p.add_argument("scene", nargs="?", default="figure1", help="scene to time (default figure1)")
    p.add_argument("--width", type=int, default=1280, help="image width, 1..16384 (default 1280)")
    p.add_argument("--height", type=int, default=720, help="image height, 1..16384 (default 720)")
    p.add_argument("--samples", type=int, default=16, help="screen-space samples per pixel, 1..4096 (default 16)")
    p.add_argument("--bands", type=int, default=3, help="SH bands, 1..4 (default 3)")
    p.add_argument("--repeat", type=int, default=7, help="timed repetitions per stage (median reported), 1..1000 (default 7)")
    p.add_argument("--gt-rays", type=int, default=256, dest="gt_rays",
                   help="rays per pixel of the ground-truth rate, traced at a quarter of the width and height "
                        "(default 256)")
    p.add_argument("--stage", choices=("all", "raster"), default="all",
                   help="'raster': only the rasterizer on the stress scene (1M triangles) (default all)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--readme", metavar="README.md",
                   help="replace the section between <!-- bench:begin --> and <!-- bench:end --> with the table")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None, help="CPU worker threads (default: all cores)")


def median_time(fn, repeat: int, sync) -> float:
    """Median wall time of fn() over `repeat` runs after one warm-up run (compiles kernels)."""
    import numpy as np

    fn()
    sync()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def median_times_interleaved(fns: dict, repeat: int, sync) -> dict:
    """Median wall time of each fn, the fns run in turn within each repetition so that every one sees
    the same machine state (turbo, other load): their ratios are taken in the same run."""
    import numpy as np

    for fn in fns.values():
        fn()
    sync()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            sync()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def thread_speedup(fn, threads: int, repeat: int, sync) -> float:
    """Median time of fn() on one worker thread over its median on `threads`, the two alternating
    within each repetition (like ``median_times_interleaved``) so that both see the same machine
    state; the pool is rebuilt and warmed outside the timed runs."""
    import numpy as np

    from . import parallel

    times = {1: [], threads: []}
    for _ in range(repeat):
        for n in times:
            parallel.set_threads(n)
            fn()  # starts the pool's threads
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times[n].append(time.perf_counter() - t0)
    parallel.set_threads(threads)
    return float(np.median(times[1]) / np.median(times[threads]))


def host_scaling(shape: tuple[int, int], threads: int, repeat: int, device, sync) -> dict:
    """The machine's own ceiling for ``thread_speedup``, measured through the same pool: a kernel
    that only computes (an FMA chain per pixel) and one that only streams memory (a scaled copy of a
    frame-sized vec4 buffer). A frame's stages sit between the two."""
    import warp as wp

    from . import buffers
    from .parallel import compute_chain, launch_rows, stream_copy

    src = buffers.empty(shape, wp.vec4, device)
    out = buffers.empty(shape, wp.vec4, device)
    src.zero_()
    chain = buffers.empty(shape, float, device)
    return {
        "compute": thread_speedup(lambda: launch_rows(compute_chain, shape, [chain], device), threads, repeat, sync),
        "stream": thread_speedup(lambda: launch_rows(stream_copy, shape, [src, out], device), threads, repeat, sync),
    }


def run(args) -> int:
    import numpy as np
    import warp as wp

    from . import cli, parallel
    from .errors import InputError
    from .filtering import deinterleave, lowpass_vector
    from .occlusion import METHODS, Frame
    from .pipeline import camera_light_sh, render, render_gbuffer, scene_radius
    from .raster import rasterize, resolve_gbuffer, upload_scene
    from .scene import load_scene
    from .settings import Settings
    from .shading import shade_fused

    if not 1 <= args.repeat <= 1000:
        raise InputError(f"--repeat: expected 1..1000, got {args.repeat}")
    for key in ("width", "height"):
        if not 1 <= getattr(args, key) <= 16384:
            raise InputError(f"--{key}: expected 1..16384 pixels, got {getattr(args, key)}")
    settings = Settings(samples=args.samples, bands=args.bands, gt_rays=args.gt_rays)
    if args.json:
        from .io import check_output_path
        check_output_path(args.json, (".json",))
    device = cli.init_warp(args.device, args.threads)
    sync = lambda: wp.synchronize_device(device)  # noqa: E731
    rep = args.repeat
    ms: dict[str, float] = {}

    def stress_raster_ms() -> float:
        stress = load_scene("stress")
        cam = stress.camera.with_size(args.width, args.height)
        ds = upload_scene(*stress.flatten(), device=device)
        return median_time(lambda: rasterize(ds, cam), rep, sync) * 1e3, stress.n_triangles

    if args.stage == "raster":
        t, n = stress_raster_ms()
        print(f"raster stress ({n} triangles, {args.width}x{args.height}, {device}, "
              f"{parallel.tile_count(device)} threads): median {t:.1f} ms over {rep} runs, "
              f"{n / (t * 1e-3) / 1e6:.1f} M triangles/s")
        if args.json:
            _write_json(args.json, {"device": str(device), "threads": parallel.tile_count(device),
                                    "raster_stress_ms": t, "triangles": n})
        return 0

    scene = load_scene(args.scene)
    cam = scene.camera.with_size(args.width, args.height)
    ds = upload_scene(*scene.flatten(), device=device)
    radius = scene_radius(scene, settings)
    light_sh = camera_light_sh(scene.lighting, cam, settings.bands)
    g = render_gbuffer(ds, cam)
    vis = rasterize(ds, cam)
    nb = settings.bands ** 2
    g_l = lowpass_vector(settings.bands, math.radians(settings.lowpass_sigma_deg))
    # The frame an engine runs (pipeline.render with want_sh=False): SSSHO shades in its sampling
    # kernel and the filters run on (irradiance, ao). "sshao_sh_buffers" is the kernel writing the
    # shT and shV buffers instead (EXR output, inspection).
    frame = Frame(camera=cam, radius=radius, light_sh=light_sh, scene=ds, lighting=scene.lighting,
                  world_to_camera=cam.view_rotation(), want_shv=False,
                  fused_light=light_sh * np.array(g_l)[:nb, None])
    from dataclasses import replace
    frame_sh = replace(frame, want_shv=True, fused_light=None)

    ms["raster"] = median_time(lambda: rasterize(ds, cam), rep, sync) * 1e3
    ms["resolve"] = median_time(lambda: resolve_gbuffer(vis, ds), rep, sync) * 1e3
    methods = {m: (lambda m=m: METHODS[m](g, frame, settings)) for m in ("ssao", "sshao", "ssdo")}
    methods["sshao_sh_buffers"] = lambda: METHODS["sshao"](g, frame_sh, settings)
    ms.update({k: v * 1e3 for k, v in median_times_interleaved(methods, rep, sync).items()})
    occ = METHODS["sshao"](g, frame, settings)
    ms["filter"] = median_time(lambda: deinterleave(occ.lit, g, radius), rep, sync) * 1e3
    ms["shade"] = median_time(lambda: shade_fused(occ.lit, g), rep, sync) * 1e3

    def frame_of(method):
        return lambda: render(scene, settings.with_(method=method), cam, device=device, dscene=ds, want_sh=False)

    frame_sshao = frame_of("sshao")
    frames = median_times_interleaved({"frame_ssao": frame_of("ssao"), "frame_sshao": frame_sshao}, rep, sync)
    ms.update({k: v * 1e3 for k, v in frames.items()})
    threads = parallel.tile_count(device)
    speedup = ceiling = None
    if wp.get_device(device).is_cpu and threads > 1:
        speedup = thread_speedup(frame_sshao, threads, rep, sync)
        ceiling = host_scaling((cam.height, cam.width), threads, rep, device, sync)
    stress_ms, stress_tris = stress_raster_ms()

    gt_rate = embree_rate = None
    if "gt" in METHODS:
        gcam = cam.with_size(max(1, args.width // 4), max(1, args.height // 4))
        gg = render_gbuffer(ds, gcam)
        gframe = Frame(camera=gcam, radius=radius, light_sh=light_sh, scene=ds, lighting=scene.lighting,
                       world_to_camera=gcam.view_rotation())
        n_rays = float(gg.coverage.numpy().sum()) * settings.gt_rays
        t = median_time(lambda: METHODS["gt"](gg, gframe, settings), rep, sync)
        gt_rate = n_rays / t / 1e6
        from .peers import embree_rate_on_gbuffer
        embree_rate = embree_rate_on_gbuffer(gg, gframe, settings, ds)

    out = {
        "device": str(device), "threads": threads, "scene": args.scene,
        "settings": {"width": args.width, "height": args.height, "samples": args.samples, "bands": args.bands,
                     "repeat": rep, "radius": radius, "gt_rays_per_pixel": settings.gt_rays},
        "stages_ms": ms,
        "ratios": {"sshao_over_ssao": ms["sshao"] / ms["ssao"], "frame_sshao_over_frame_ssao": ms["frame_sshao"] / ms["frame_ssao"],
                   "ssdo_over_sshao": ms["ssdo"] / ms["sshao"],
                   "sshao_sh_buffers_over_ssao": ms["sshao_sh_buffers"] / ms["ssao"]},
        "raster_stress_ms": stress_ms, "stress_triangles": stress_tris,
        "raster_stress_mtris_per_s": stress_tris / (stress_ms * 1e-3) / 1e6,
        "thread_speedup": speedup, "host_speedup": ceiling, "gt_mrays_per_s": gt_rate, "embree_mrays_per_s": embree_rate,
    }
    table = _format_table(out)
    print(table)
    if args.json:
        _write_json(args.json, out)
    if args.readme:
        from .validate import update_readme
        cmd = (f"warp-sshao bench {args.scene} --width {args.width} --height {args.height} --samples {args.samples} "
               f"--bands {args.bands} --repeat {rep}")
        update_readme(Path(args.readme), f"Measured by `{cmd}` on this machine ({out['device']}, "
                      f"{out['threads']} threads):\n\n```\n{table}\n```", "<!-- bench:begin -->", "<!-- bench:end -->")
    return 0


def _write_json(path: str, data: dict) -> None:
    from .io import atomic_output

    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n")


def _format_table(out: dict) -> str:
    lines = []
    print = lines.append  # noqa: A001  (collect the lines of the table)
    s = out["settings"]
    print(f"warp-sshao bench: {out['scene']} {s['width']}x{s['height']}, {s['samples']} samples, {s['bands']} bands, "
          f"device {out['device']}, {out['threads']} threads, median of {s['repeat']} after warm-up")
    print(f"{'stage':<14}{'ms':>10}")
    for k, v in out["stages_ms"].items():
        print(f"{k:<14}{v:>10.2f}")
    r = out["ratios"]
    print(f"sshao/ssao (sampling kernels) {r['sshao_over_ssao']:.3f}   frame sshao/ssao {r['frame_sshao_over_frame_ssao']:.3f}"
          f"   ssdo/sshao {r['ssdo_over_sshao']:.3f}")
    print(f"raster stress: {out['raster_stress_ms']:.1f} ms for {out['stress_triangles']} triangles "
          f"({out['raster_stress_mtris_per_s']:.1f} M triangles/s)")
    if out["thread_speedup"] is not None:
        print(f"thread speedup (SSSHO frame, {out['threads']} threads over 1): {out['thread_speedup']:.2f}x")
        h = out["host_speedup"]
        print(f"  this machine's ceiling, same pool: compute-only kernel {h['compute']:.2f}x, "
              f"memory-streaming kernel {h['stream']:.2f}x")
    if out["gt_mrays_per_s"] is not None:
        emb = out["embree_mrays_per_s"]
        print(f"ground truth: {out['gt_mrays_per_s']:.2f} M rays/s" +
              (f"; Embree (embreex) on the same rays: {emb:.2f} M rays/s" if emb else "; Embree not installed"))
    return "\n".join(lines)
