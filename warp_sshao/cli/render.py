"""``warp-sshao render`` and ``warp-sshao scenes``."""
from __future__ import annotations

from . import options

import contextlib
import sys
import time
from pathlib import Path

from ..errors import InputError

MIN_FPS, MAX_FPS = 0.01, 100.0  # GIF frame delays of 100 s .. 1/100 s


def add_arguments(p) -> None:
    options.add_scene_args(p)
    options.add_settings_args(p)
    p.add_argument("--out", default="out/render.png",
                   help="output file: .exr (all channels, docs/conventions.md) or .png (tone-mapped sRGB); "
                        ".gif with --orbit; .png with --compare. The folder must exist (out/ is created) "
                        "(default out/render.png)")
    p.add_argument("--compare", metavar="M1,M2,...",
                   help="render these methods (e.g. ssao,sshao,gt) into one labelled side-by-side PNG with a close-up")
    p.add_argument("--orbit", type=int, metavar="FRAMES",
                   help="render FRAMES frames (2..3600) of the camera orbiting the scene's target, with animated "
                        "meshes moving, to a .gif")
    p.add_argument("--fps", type=float, default=24.0,
                   help=f"frame rate of --orbit's GIF and time step of mesh animations, {MIN_FPS:g}..{MAX_FPS:g} "
                        f"(GIF frame delays are whole hundredths of a second) (default 24)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")


def _output_path(args) -> Path:
    """The validated output path; its folder may be missing only when it is out/, which the render
    creates once every input has been accepted."""
    from ..io import check_output_path

    formats = (".gif",) if args.orbit else (".png",) if args.compare else (".exr", ".png")
    out = Path(args.out)
    return check_output_path(out, formats, create_folder=out.parent == Path("out"))


def _check_animation_reach(scene, frames: int, fps: float) -> None:
    """Every animated mesh stays within the supported coordinates over the whole orbit."""
    from ..scene.meshio import MAX_COORD

    t_end = (frames - 1) / fps
    for m in scene.meshes:
        if m.animation is not None and m.n_triangles:
            reach = m.animation.reach(m.vertices, t_end)
            if not reach <= MAX_COORD:
                raise InputError(f"mesh '{m.name}': its animation moves vertices to {reach:.3g} by t = {t_end:g} s "
                                 f"(--orbit {frames} at --fps {fps:g}), beyond the supported +-{MAX_COORD:g}")


def _compare_methods(text: str) -> list[str]:
    from ..settings import METHODS

    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS or m == "gbuffer"]
    if not methods or bad:
        raise InputError(f"--compare: expected a comma-separated list of {', '.join(m for m in METHODS if m != 'gbuffer')}"
                         f", got {text!r}")
    return methods


def _summary(out: Path, what: str, timings: dict, elapsed: float) -> str:
    stages = " ".join(f"{k} {v * 1e3:.1f} ms" for k, v in timings.items() if k != "upload")
    return f"wrote {options.one_line(out)} ({what}) in {elapsed:.2f} s | {stages}"


def write_result(result, out: Path) -> None:
    from ..io import to_display, write_exr, write_png

    if out.suffix.lower() == ".exr":
        write_exr(out, result.channels(), result.header())
    else:
        write_png(out, to_display(result.display_image(), tone=result.rgb is not None))


def run(args) -> int:

    # Everything is validated before anything is created: arguments, the output path (with a probe
    # file), the device and threads, the scene with its memory estimate.
    if args.orbit is not None and not 2 <= args.orbit <= 3600:
        raise InputError(f"--orbit: expected 2..3600 frames, got {args.orbit}")
    if not MIN_FPS <= args.fps <= MAX_FPS:
        raise InputError(f"--fps: expected a frame rate in [{MIN_FPS:g}, {MAX_FPS:g}] (GIF frame delays are "
                         f"whole hundredths of a second, up to 655 s), got {args.fps:g}")
    methods = _compare_methods(args.compare) if args.compare is not None else None
    out = _output_path(args)
    options.check_threads(args.threads)
    scene, camera, settings = options.load_inputs(args, frames=args.orbit or 1)  # GIF frames stay in memory
    if args.orbit:
        _check_animation_reach(scene, args.orbit, args.fps)
    device = options.init_warp(args.device, args.threads)
    made_folder = not out.parent.exists()
    if made_folder:
        out.parent.mkdir()
    try:
        return _render(args, scene, camera, settings, device, methods, out)
    except BaseException:
        if made_folder:
            with contextlib.suppress(OSError):
                out.parent.rmdir()  # only if still empty
        raise


def _render(args, scene, camera, settings, device, methods, out: Path) -> int:
    t0 = time.perf_counter()
    if methods:
        from ..viz.compare import render_comparison

        timings = render_comparison(scene, camera, settings, methods, device, out, progress=not args.quiet)
        what = f"{', '.join(methods)} side by side, {camera.width}x{camera.height}"
    elif args.orbit:
        from ..viz.animate import render_orbit

        timings = render_orbit(scene, camera, settings, device, out, args.orbit, args.fps, progress=not args.quiet)
        what = f"{args.orbit} frames of {settings.method}, median frame {timings['frame'] * 1e3:.1f} ms"
    else:
        from tqdm import tqdm

        from ..render.pipeline import render

        # A stage bar, shown only when the render takes over a second; the ray-traced methods draw
        # their own per-pixel bar instead.
        t_start = time.perf_counter()
        staged = not args.quiet and settings.method not in ("gt", "reference")
        try:
            with tqdm(total=1 if settings.method == "gbuffer" else 4, desc=settings.method, delay=1.0,
                      disable=not staged, leave=False) as bar:
                result = render(scene, settings, camera, device=device, progress=not args.quiet,
                                want_sh=out.suffix.lower() == ".exr", on_stage=lambda _stage: bar.update(1))
        except KeyboardInterrupt:
            if staged and time.perf_counter() - t_start > 1.0:
                sys.stderr.write("\n")  # end the bar's line before the CLI's one-line message
            raise
        write_result(result, out)
        timings = result.timings
        count = f"{settings.gt_rays} rays" if settings.method in ("gt", "reference") else f"{settings.samples} samples"
        what = f"{settings.method}, {camera.width}x{camera.height}, {count}, {settings.bands} bands, " \
               f"R={result.radius:.3g}, device {device}"
        empty = result.gbuffer.coverage.numpy().sum() == 0
        if empty and not args.quiet:
            print("warp-sshao: note: no geometry is visible from this camera; the image is empty", file=sys.stderr)
    if not args.quiet:
        print(_summary(out, what, timings, time.perf_counter() - t0))
    return 0
