"""Timing for ``warp-sshao bench``: medians after warm-up (compilation excluded), the thread speedup
and the host's own scaling probes, and the bench table."""
from __future__ import annotations

import json
import time
from pathlib import Path

# SSSHO's sampling kernel and frame within this factor of SSAO's at equal samples: the cost claim
# that bench prints and validate decides
COST_RATIO_TARGET = 1.15
# the frame with temporal accumulation (reprojection, tests, blend) within this factor of the frame without
TEMPORAL_RATIO_TARGET = 1.10
# the frame with the one bounce (--indirect) within this factor of the frame without
INDIRECT_RATIO_TARGET = 1.5


def engine_frame(scene, settings, camera, device, dscene, history=None):
    """The frame that bench and validate time: ``pipeline.render`` with want_sh=False, as an engine
    runs it (SSSHO shades in its sampling kernel; no SH buffers are stored); `history` (a
    ``render.temporal.History``) adds temporal accumulation."""
    from ..render.pipeline import render

    return lambda: render(scene, settings, camera, device=device, dscene=dscene, want_sh=False, history=history)


def frame_stage_medians(scene, settings, camera, device, dscene, repeat: int) -> dict:
    """Median seconds of each stage of ``engine_frame`` over `repeat` runs after one warm-up run
    (compiles kernels, fills the buffer pool), and of the whole frame without the upload ("frame")."""
    import numpy as np

    frame = engine_frame(scene, settings, camera, device, dscene)
    frame()
    runs = [frame().timings for _ in range(repeat)]
    out = {k: float(np.median([t[k] for t in runs])) for k in runs[0]}
    out["frame"] = float(np.median([sum(t.values()) - t.get("upload", 0.0) for t in runs]))
    return out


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

    from ..runtime import parallel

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

    from ..runtime import buffers
    from ..runtime.parallel import launch_rows
    from .probes import compute_chain, stream_copy

    src = buffers.empty(shape, wp.vec4, device)
    out = buffers.empty(shape, wp.vec4, device)
    src.zero_()
    chain = buffers.empty(shape, float, device)
    return {
        "compute": thread_speedup(lambda: launch_rows(compute_chain, shape, [chain], device), threads, repeat, sync),
        "stream": thread_speedup(lambda: launch_rows(stream_copy, shape, [src, out], device), threads, repeat, sync),
    }


def _write_json(path: str, data: dict) -> None:
    from ..io import atomic_output

    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n")


def _format_table(out: dict) -> str:
    lines = []
    print = lines.append  # noqa: A001  (collect the lines of the table)
    s = out["settings"]
    print(f"warp-sshao bench: {out['scene']} {s['width']}x{s['height']}, {s['samples']} samples, {s['bands']} bands, "
          f"device {out['device']} ({out['isa']}, {out['lanes']} pixel lanes), {out['threads']} threads, "
          f"median of {s['repeat']} after warm-up")
    print(f"{'stage':<14}{'ms':>10}")
    for k, v in out["stages_ms"].items():
        print(f"{k:<14}{v:>10.2f}")
    r = out["ratios"]
    print(f"sshao/ssao (sampling kernels) {r['sshao_over_ssao']:.3f}   frame sshao/ssao {r['frame_sshao_over_frame_ssao']:.3f}"
          f" (target <= {COST_RATIO_TARGET})   ssdo/sshao {r['ssdo_over_sshao']:.3f}")
    print(f"sshao bitmask/ssao {r['sshao_bitmask_over_ssao']:.3f}   sshao horizon/ssao {r['sshao_horizon_over_ssao']:.3f}"
          f"   gtao/ssao {r['gtao_over_ssao']:.3f}   vbao/ssao {r['vbao_over_ssao']:.3f}")
    if "exit_layer_over_raster" in r:
        print(f"exit layer / raster {r['exit_layer_over_raster']:.3f}   frame sshao --visibility bitmask / frame ssao "
              f"{r['frame_sshao_bitmask_over_frame_ssao']:.3f}")
    if "frame_temporal_over_frame_sshao" in r:
        print(f"temporal accumulation: frame sshao --temporal / without {r['frame_temporal_over_frame_sshao']:.3f}, "
              f"--visibility bitmask (the default) {r['frame_bitmask_temporal_over_frame_bitmask']:.3f} "
              f"(target <= {TEMPORAL_RATIO_TARGET})")
    if "frame_indirect_over_frame_sshao" in r:
        print(f"one bounce (--indirect): frame sshao / without {r['frame_indirect_over_frame_sshao']:.3f}, "
              f"frame sshao --visibility bitmask / without {r['frame_bitmask_indirect_over_frame_bitmask']:.3f}"
              f" (target <= {INDIRECT_RATIO_TARGET})")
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
