"""``warp-sshao bench``: median time of every stage after warm-up (compilation excluded), the ratios
that matter, printed as a table and written as JSON. Benchmarks are commands, never timed tests."""
from __future__ import annotations

import math
import sys
from pathlib import Path

from . import options


def add_arguments(p) -> None:
    p.add_argument("scene", nargs="?", default="figure1", help="scene to time (default figure1)")
    p.add_argument("--width", type=int, default=1280, help=f"image width, 1..{options.MAX_SIDE} (default 1280)")
    p.add_argument("--height", type=int, default=720, help=f"image height, 1..{options.MAX_SIDE} (default 720)")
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
    p.add_argument("--equal-error", action="store_true", dest="equal_error",
                   help="also the equal-error comparison with ray tracing: each estimator's AO RMSE against a "
                        "ray-traced truth, the rays per pixel Embree needs for the same RMSE, and the time ratio "
                        "(JSON equal_error_speedup_vs_embree: the best estimator's; minutes at 1280x720)")
    p.add_argument("--estimators", default=None,
                   help="comma-separated screen-space methods of --equal-error (default: every screen-space AO "
                        "estimator registered, e.g. ssao,sshao)")
    p.add_argument("--truth-rays", type=int, default=1024, dest="truth_rays",
                   help="rays per pixel of --equal-error's truth, 1..65536 (default 1024)")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None, help=options.THREADS_HELP)
    p.add_argument("--quiet", action="store_true", help="no status lines or compilation note (the table is still printed)")


def run(args) -> int:
    import numpy as np
    import warp as wp

    from ..errors import InputError
    from ..render.filtering import deinterleave, lowpass_vector
    from ..render.occlusion import METHODS, Frame
    from ..render.pipeline import camera_light_sh, render_gbuffer, scene_radius
    from ..render.raster import exit_layer, rasterize, resolve_gbuffer, upload
    from ..render.shading import shade_fused
    from ..runtime import parallel
    from ..scene.files import load_scene
    from ..settings import Settings
    from ..study.bench import (
        _format_table,
        _write_json,
        engine_frame,
        host_scaling,
        median_time,
        median_times_interleaved,
        thread_speedup,
    )

    if not 1 <= args.repeat <= 1000:
        raise InputError(f"--repeat: expected 1..1000, got {args.repeat}")
    for key in ("width", "height"):
        options.check_side(key, getattr(args, key))
    settings = Settings(samples=args.samples, bands=args.bands, gt_rays=args.gt_rays)
    estimators = None
    if args.equal_error:
        from ..study.equal_error import default_estimators
        if not 1 <= args.truth_rays <= 65536:
            raise InputError(f"--truth-rays: expected 1..65536, got {args.truth_rays}")
        known = default_estimators()
        estimators = [m.strip() for m in args.estimators.split(",") if m.strip()] if args.estimators else known
        bad = [m for m in estimators if m not in known]
        if bad or not estimators:
            raise InputError(f"--estimators: expected a comma-separated list of {', '.join(known)}, "
                             f"got {args.estimators!r}")
        try:
            import embreex  # noqa: F401
        except ImportError:
            raise InputError("--equal-error: needs Embree's Python binding (pip install embreex)") from None
    if args.json:
        from ..io import check_output_path
        check_output_path(args.json, (".json",))
    if args.readme:
        from ..study.validate import check_readme
        check_readme(args.readme, "<!-- bench:begin -->", "<!-- bench:end -->")
    options.check_threads(args.threads)
    options.check_scene_memory(args.scene, (args.width, args.height))
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    sync = lambda: wp.synchronize_device(device)  # noqa: E731
    status = options.Status("bench", 1 if args.stage == "raster" else 7, args.quiet)
    rep = args.repeat
    ms: dict[str, float] = {}

    def stress_raster_ms() -> float:
        stress = load_scene("stress")
        cam = stress.camera.with_size(args.width, args.height)
        ds = upload(stress, 0.0, device=device)
        return median_time(lambda: rasterize(ds, cam), rep, sync) * 1e3, stress.n_triangles

    if args.stage == "raster":
        status(f"rasterizing the stress scene, {rep} times")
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
    ds = upload(scene, 0.0, device=device)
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

    status(f"raster, resolve and exit layer ({args.scene}, {args.width}x{args.height}, {rep} runs each after a warm-up)")
    ms["raster"] = median_time(lambda: rasterize(ds, cam), rep, sync) * 1e3
    ms["resolve"] = median_time(lambda: resolve_gbuffer(vis, ds), rep, sync) * 1e3
    # the bitmask's second raster pass (GBuffer.exit, made once per frame; the kernel rows below reuse it)
    ms["exit_layer"] = median_time(lambda: exit_layer(g), rep, sync) * 1e3
    # "sshao" is the paper's point estimator; sshao_horizon / sshao_bitmask the slice walk's SSSHO
    points = settings.with_(visibility="points")
    methods = {m: (lambda m=m: METHODS[m](g, frame, points)) for m in ("ssao", "sshao", "ssdo", "gtao", "vbao")}
    for vis in ("horizon", "bitmask"):
        methods[f"sshao_{vis}"] = lambda vis=vis: METHODS["sshao"](g, frame, settings.with_(visibility=vis))
    methods["sshao_sh_buffers"] = lambda: METHODS["sshao"](g, frame_sh, points)
    status("sampling kernels: ssao, sshao, ssdo, gtao, vbao, sshao horizon and bitmask, sshao writing SH buffers")
    ms.update({k: v * 1e3 for k, v in median_times_interleaved(methods, rep, sync).items()})
    status("filter and shade")
    occ = METHODS["sshao"](g, frame, points)
    ms["filter"] = median_time(lambda: deinterleave(occ.lit, g, radius), rep, sync) * 1e3
    ms["shade"] = median_time(lambda: shade_fused(occ.lit, g), rep, sync) * 1e3

    def frame_of(method):
        return engine_frame(scene, points.with_(method=method), cam, device, ds)

    frame_sshao = frame_of("sshao")
    # the same frames with temporal accumulation, a still camera (reprojection, tests and blend cost
    # the same for any motion): the warm-up run starts the history, every timed frame blends
    from ..render.temporal import History
    history, history_bitmask = History(), History()
    history.prime(0.0, cam)
    history_bitmask.prime(0.0, cam)
    status("whole frames: ssao; sshao (points and bitmask) alone, with temporal accumulation and with the "
           "one bounce")
    bitmask = settings.with_(visibility="bitmask")
    frames = median_times_interleaved({"frame_ssao": frame_of("ssao"), "frame_sshao": frame_sshao,
                                       "frame_sshao_temporal": engine_frame(scene, points, cam, device, ds,
                                                                            history),
                                       "frame_sshao_indirect": engine_frame(scene, points.with_(indirect="on"), cam,
                                                                            device, ds),
                                       "frame_sshao_bitmask": engine_frame(scene, bitmask, cam, device, ds),
                                       "frame_sshao_bitmask_temporal": engine_frame(scene, bitmask, cam, device, ds,
                                                                                    history_bitmask),
                                       "frame_sshao_bitmask_indirect": engine_frame(
                                           scene, bitmask.with_(indirect="on"), cam, device, ds)}, rep, sync)
    ms.update({k: v * 1e3 for k, v in frames.items()})
    threads = parallel.tile_count(device)
    speedup = ceiling = None
    status(f"thread speedup ({threads} threads over 1) and this machine's ceiling"
           if wp.get_device(device).is_cpu and threads > 1 else "thread speedup: skipped (one worker)")
    if wp.get_device(device).is_cpu and threads > 1:
        speedup = thread_speedup(frame_sshao, threads, rep, sync)
        ceiling = host_scaling((cam.height, cam.width), threads, rep, device, sync)
    status("raster stress scene (over 1M triangles)")
    stress_ms, stress_tris = stress_raster_ms()

    gt_rate = embree_rate = None
    status(f"ground-truth rays ({settings.gt_rays} per pixel at a quarter of the size), and Embree on the same rays")
    if "gt" in METHODS:
        gcam = cam.with_size(max(1, args.width // 4), max(1, args.height // 4))
        gg = render_gbuffer(ds, gcam)
        gframe = Frame(camera=gcam, radius=radius, light_sh=light_sh, scene=ds, lighting=scene.lighting,
                       world_to_camera=gcam.view_rotation())
        n_rays = float(gg.coverage.numpy().sum()) * settings.gt_rays
        t = median_time(lambda: METHODS["gt"](gg, gframe, settings), rep, sync)
        gt_rate = n_rays / t / 1e6
        from ..study.peers import embree_rate_on_gbuffer
        embree_rate = embree_rate_on_gbuffer(gg, gframe, settings, ds)

    out = {
        "device": str(device), "threads": threads, "scene": args.scene, "isa": parallel.device_isa(device),
        "lanes": parallel.pixel_lanes(device),
        "settings": {"width": args.width, "height": args.height, "samples": args.samples, "bands": args.bands,
                     "repeat": rep, "radius": radius, "gt_rays_per_pixel": settings.gt_rays},
        "stages_ms": ms,
        "ratios": {"sshao_over_ssao": ms["sshao"] / ms["ssao"],
                   "frame_sshao_over_frame_ssao": ms["frame_sshao"] / ms["frame_ssao"],
                   "ssdo_over_sshao": ms["ssdo"] / ms["sshao"],
                   "sshao_sh_buffers_over_ssao": ms["sshao_sh_buffers"] / ms["ssao"],
                   "frame_temporal_over_frame_sshao": ms["frame_sshao_temporal"] / ms["frame_sshao"],
                   "frame_bitmask_temporal_over_frame_bitmask": ms["frame_sshao_bitmask_temporal"]
                   / ms["frame_sshao_bitmask"],
                   "frame_indirect_over_frame_sshao": ms["frame_sshao_indirect"] / ms["frame_sshao"],
                   "frame_bitmask_indirect_over_frame_bitmask": ms["frame_sshao_bitmask_indirect"]
                   / ms["frame_sshao_bitmask"],
                   "sshao_bitmask_over_ssao": ms["sshao_bitmask"] / ms["ssao"],
                   "exit_layer_over_raster": ms["exit_layer"] / ms["raster"],
                   "frame_sshao_bitmask_over_frame_ssao": ms["frame_sshao_bitmask"] / ms["frame_ssao"],
                   "sshao_horizon_over_ssao": ms["sshao_horizon"] / ms["ssao"],
                   "gtao_over_ssao": ms["gtao"] / ms["ssao"], "vbao_over_ssao": ms["vbao"] / ms["ssao"]},
        "raster_stress_ms": stress_ms, "stress_triangles": stress_tris,
        "raster_stress_mtris_per_s": stress_tris / (stress_ms * 1e-3) / 1e6,
        "thread_speedup": speedup, "host_speedup": ceiling, "gt_mrays_per_s": gt_rate, "embree_mrays_per_s": embree_rate,
    }
    if estimators:
        from ..study.equal_error import equal_error, format_equal_error
        out["equal_error"] = equal_error(scene, cam, settings, device, estimators, args.truth_rays, rep, threads,
                                         progress=lambda line: print(line, file=sys.stderr, flush=True))
        out["equal_error_speedup_vs_embree"] = out["equal_error"]["equal_error_speedup_vs_embree"]
    table = _format_table(out)
    if estimators:
        table += "\n" + format_equal_error(out["equal_error"])
    print(table)
    if args.json:
        _write_json(args.json, out)
    if args.readme:
        from ..study.validate import update_readme
        cmd = (f"warp-sshao bench {args.scene} --width {args.width} --height {args.height} --samples {args.samples} "
               f"--bands {args.bands} --repeat {rep}")
        update_readme(Path(args.readme), f"Measured by `{cmd}` on this machine ({out['device']}, {out['isa']}, "
                      f"{out['threads']} threads):\n\n```\n{table}\n```", "<!-- bench:begin -->", "<!-- bench:end -->")
    return 0
