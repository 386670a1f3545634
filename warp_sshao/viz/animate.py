"""``render --orbit``: the camera circles the scene's target while animated meshes move. Nothing is
precomputed between frames (the paper's point): every frame rasterizes, samples, filters and shades;
with a history (``render.temporal``) each frame's filtered occlusion is blended with the last ones.

Frame k (of `frames`) sees the camera turned by 2 pi k / frames and the meshes at time k / fps. The
output is one animated GIF, or one file per frame where `out` is a printf-style pattern
(``DIR/%03d.exr``: all channels, motion vectors included; ``.png``)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..io import to_display, write_animation, write_exr, write_png
from ..scene.camera import orbit_camera  # noqa: F401  (re-exported: the orbit's camera)


def is_frame_pattern(out) -> bool:
    """True where `out` names one file per frame (a printf-style pattern such as ``%03d``)."""
    return "%" in Path(out).name


def frame_path(out, k: int) -> Path:
    return Path(str(out) % k)


def render_orbit(scene, camera, settings, device, out, frames: int, fps: float, progress=True,
                 history: int | None = None, exposure: float = 0.0) -> dict:
    """Render the orbit to `out`; `history`: the temporal history length (``temporal.History``),
    None for frames rendered alone. Returns {"frame": median seconds per frame, the first left out}."""
    from tqdm import tqdm

    from ..render.pipeline import render
    from ..render.raster import upload
    from ..render.temporal import History, motion_vectors

    per_frame = is_frame_pattern(out)
    exr = per_frame and Path(out).suffix.lower() == ".exr"
    step = 2.0 * math.pi / frames
    hist = History(history) if history else None
    prev = (-1.0 / fps, orbit_camera(camera, -step))  # the frame before the first: its motion vectors
    if hist:
        hist.prime(*prev)
    images, times = [], []
    for k in tqdm(range(frames), desc="frames", disable=not progress, leave=False):
        cam = orbit_camera(camera, step * k)
        t0 = time.perf_counter()
        ds = upload(scene, k / fps, device=device)
        res = render(scene, settings, cam, device=device, t=k / fps, dscene=ds, want_sh=exr, history=hist)
        if exr and res.gbuffer.motion is None:
            motion_vectors(res.gbuffer, scene, k / fps, cam, *prev)
        prev = (k / fps, cam)
        times.append(time.perf_counter() - t0)
        if exr:
            header = res.header()
            header.update(frame=str(k), time=repr(k / fps), temporal=str(history or 0))
            write_exr(frame_path(out, k), res.channels(), header)
        elif per_frame:
            write_png(frame_path(out, k), to_display(res.display_image(scene.lighting), tone=res.rgb is not None,
                                                     exposure=exposure))
        else:
            images.append(to_display(res.display_image(scene.lighting), tone=res.rgb is not None, exposure=exposure))
    if not per_frame:
        write_animation(out, images, fps)
    steady = times[1:] if len(times) > 2 else times  # the first frame compiles kernels
    return {"frame": float(np.median(steady))}
