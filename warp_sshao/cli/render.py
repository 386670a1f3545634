"""``warp-sshao render`` and ``warp-sshao scenes``."""
from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

from ..errors import InputError
from ..settings import DEFAULT_HISTORY, MAX_HISTORY, RAY_TRACED, budget_text, walks_slices
from . import options

MIN_FPS, MAX_FPS = 0.01, 100.0  # GIF frame delays of 100 s .. 1/100 s


def add_arguments(p) -> None:
    options.add_scene_args(p)
    options.add_settings_args(p)
    p.add_argument("--out", default=None,
                   help="output file: .exr (all channels, docs/conventions.md) or .png (tone-mapped sRGB); "
                        "with --orbit a .gif, or one file per frame from a printf-style pattern such as "
                        "DIR/%%03d.exr or DIR/%%03d.png; .png with --compare. The folder must exist (out/ is "
                        "created) (default out/SCENE_METHOD.png, out/SCENE_METHOD_orbit.gif, out/SCENE_compare.png)")
    p.add_argument("--exposure", type=float, default=0.0,
                   help="PNG/GIF brightness in stops: radiance x 2^EXPOSURE before the tone curve, which keeps "
                        "values up to 0.5 (mid-grey) as they are and rolls higher ones off towards white (default 0)")
    p.add_argument("--compare", metavar="M1,M2,...",
                   help="render these methods (e.g. ssao,sshao,gt) into one labelled side-by-side PNG with a close-up")
    p.add_argument("--orbit", type=int, metavar="FRAMES",
                   help="render FRAMES frames (2..3600) of the camera orbiting the scene's target, with animated "
                        "meshes moving, to a .gif or one file per frame (--out DIR/%%03d.exr)")
    p.add_argument("--fps", type=float, default=24.0,
                   help=f"frame rate of --orbit's GIF and time step of mesh animations, {MIN_FPS:g}..{MAX_FPS:g} "
                        f"(GIF frame delays are whole hundredths of a second) (default 24)")
    p.add_argument("--temporal", action="store_true",
                   help="with --orbit: blend each frame's filtered occlusion with the reprojected history of the "
                        "last frames (the pattern changes every frame; screen-space methods)")
    p.add_argument("--history", type=int, default=None, metavar="FRAMES",
                   help=f"--temporal's history length N: frames blended with weight 1/N, 1..{MAX_HISTORY} "
                        f"(default {DEFAULT_HISTORY})")
    p.add_argument("--quiet", action="store_true", help="no progress bar, compilation note or summary")


def default_output(scene_name: str, method: str, orbit: bool = False, compare: bool = False) -> Path:
    """out/SCENE_METHOD.png (out/SCENE_METHOD_orbit.gif, out/SCENE_compare.png), the scene's name
    reduced to letters, digits, '-' and '_'."""
    import re

    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", scene_name).strip("_") or "scene"
    if compare:
        return Path("out") / f"{stem}_compare.png"
    return Path("out") / (f"{stem}_{method}_orbit.gif" if orbit else f"{stem}_{method}.png")


def _output_path(args, scene_name: str | None = None, method: str | None = None) -> Path:
    """The validated output path: --out, else the default named after the scene and method. Its
    folder may be missing only when it is out/, which the render creates once every input has been
    accepted."""
    from ..io import check_output_path
    from ..viz.animate import frame_path, is_frame_pattern

    out = Path(args.out) if args.out else default_output(scene_name, method, bool(args.orbit), bool(args.compare))
    if is_frame_pattern(out):
        if not args.orbit:
            raise InputError(f"--out '{options.one_line(out)}': a per-frame pattern ('%') needs --orbit")
        try:
            first, second = frame_path(out, 0), frame_path(out, 1)
        except (TypeError, ValueError):
            first = second = None
        if first is None or first == second or "%" in str(out.parent):
            raise InputError(f"--out '{options.one_line(out)}': expected one integer field in the file name, "
                             f"such as DIR/%03d.exr")
        check_output_path(first, (".exr", ".png"), create_folder=out.parent == Path("out"))
        return out
    if args.orbit and out.suffix.lower() in (".exr", ".png"):
        raise InputError(f"--out '{options.one_line(out)}': with --orbit, expected a .gif or one file per frame "
                         f"from a pattern such as DIR/%03d{out.suffix.lower()}")
    formats = (".gif",) if args.orbit else (".png",) if args.compare else (".exr", ".png")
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


def write_result(result, out: Path, lighting=None, exposure: float = 0.0) -> None:
    """EXR: every channel as rendered; PNG: the display image with `lighting`'s sky as background."""
    from ..io import to_display, write_exr, write_png

    if out.suffix.lower() == ".exr":
        write_exr(out, result.channels(), result.header())
    else:
        write_png(out, to_display(result.display_image(lighting), tone=result.rgb is not None, exposure=exposure))


def run(args) -> int:

    # Everything is validated before anything is created: arguments, the output path (with a probe
    # file), the device and threads, the scene with its memory estimate.
    if args.orbit is not None and not 2 <= args.orbit <= 3600:
        raise InputError(f"--orbit: expected 2..3600 frames, got {args.orbit}")
    if not MIN_FPS <= args.fps <= MAX_FPS:
        raise InputError(f"--fps: expected a frame rate in [{MIN_FPS:g}, {MAX_FPS:g}] (GIF frame delays are "
                         f"whole hundredths of a second, up to 655 s), got {args.fps:g}")
    if not -20.0 <= args.exposure <= 20.0:
        raise InputError(f"--exposure: expected stops in [-20, 20], got {args.exposure}")
    if args.history is not None and not args.temporal:
        raise InputError("--history: needs --temporal")
    if args.temporal and not args.orbit:
        raise InputError("--temporal: needs --orbit FRAMES (the history is carried from frame to frame)")
    if args.history is not None and not 1 <= args.history <= MAX_HISTORY:
        raise InputError(f"--history: expected 1..{MAX_HISTORY} frames, got {args.history}")
    methods = _compare_methods(args.compare) if args.compare is not None else None
    if methods and getattr(args, "onscreen_emitters", False) and args.method is None:
        # each panel takes its own method; on-screen senders are for the ray-traced panels listed
        args.method = next((m for m in methods if m in RAY_TRACED), None)
    out = _output_path(args) if args.out else None  # the default's name needs the scene
    options.check_threads(args.threads)
    gif = args.orbit and not (args.out and "%" in Path(args.out).name)
    scene, camera, settings = options.load_inputs(args, frames=args.orbit if gif else 1)  # GIF frames stay in memory
    if args.temporal and settings.method in ("gbuffer", "gt", "reference"):
        raise InputError(f"--temporal: applies to the screen-space methods, not --method {settings.method}")
    history = (DEFAULT_HISTORY if args.history is None else args.history) if args.temporal else None
    out = out or _output_path(args, scene.name, settings.method)
    if args.samples is not None and not methods and walks_slices(settings) and not args.quiet:
        walk = settings.method if settings.method != "sshao" else f"sshao --visibility {settings.visibility}"
        print(f"warp-sshao: note: --samples sets the point estimators' budget; {walk} walks "
              f"{budget_text(settings)} (--slices, --steps)", file=sys.stderr)
    if args.orbit:
        _check_animation_reach(scene, args.orbit, args.fps)
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    made_folder = not out.parent.exists()
    if made_folder:
        out.parent.mkdir()
    try:
        return _render(args, scene, camera, settings, device, methods, out, history)
    except BaseException:
        if made_folder:
            with contextlib.suppress(OSError):
                out.parent.rmdir()  # only if still empty
        raise


def _render(args, scene, camera, settings, device, methods, out: Path, history: int | None) -> int:
    t0 = time.perf_counter()
    if methods:
        from ..viz.compare import render_comparison

        timings = render_comparison(scene, camera, settings, methods, device, out, progress=not args.quiet,
                                    exposure=args.exposure)
        what = f"{', '.join(methods)} side by side, {camera.width}x{camera.height}"
    elif args.orbit:
        from ..viz.animate import frame_path, render_orbit

        timings = render_orbit(scene, camera, settings, device, out, args.orbit, args.fps, progress=not args.quiet,
                               history=history, exposure=args.exposure)
        what = f"{args.orbit} frames of {settings.method}" + (f", temporal (history {history})" if history else "") \
            + f", median frame {timings['frame'] * 1e3:.1f} ms"
        if "%" in str(out):  # one file per frame: name the first and the last
            out = f"{frame_path(out, 0)} .. {frame_path(out, args.orbit - 1).name}"
    else:
        from tqdm import tqdm

        from ..render.pipeline import render, warm_up

        # compile and load the frame's kernels first: the stage times and the total are the render's own
        want_sh = out.suffix.lower() == ".exr"
        dscene = warm_up(scene, settings, camera, device, want_sh=want_sh)
        t0 = time.perf_counter()
        # A stage bar, shown only when the render takes over a second; the ray-traced methods draw
        # their own per-pixel bar instead.
        t_start = time.perf_counter()
        staged = not args.quiet and settings.method not in ("gt", "reference")
        try:
            stages = 1 if settings.method == "gbuffer" else 4 + (settings.indirect == "on")
            with tqdm(total=stages, desc=settings.method, delay=1.0, disable=not staged, leave=False) as bar:
                result = render(scene, settings, camera, device=device, dscene=dscene, progress=not args.quiet,
                                want_sh=want_sh, on_stage=lambda _stage: bar.update(1))
        except KeyboardInterrupt:
            if staged and time.perf_counter() - t_start > 1.0:
                sys.stderr.write("\n")  # end the bar's line before the CLI's one-line message
            raise
        write_result(result, out, scene.lighting, args.exposure)
        timings = result.timings
        count = f"{settings.gt_rays} rays" if settings.method in ("gt", "reference") else budget_text(settings)
        what = f"{settings.method}, {camera.width}x{camera.height}, {count}, {settings.bands} bands, " \
               f"R={result.radius:.3g}, device {device}"
        empty = result.gbuffer.coverage.numpy().sum() == 0
        if empty and not args.quiet:
            print("warp-sshao: note: no geometry is visible from this camera; the image is empty", file=sys.stderr)
    if not args.quiet:
        print(_summary(out, what, timings, time.perf_counter() - t0))
    return 0
