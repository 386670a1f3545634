"""``warp-sshao inspect``: arguments and the run; the views are built in ``viz.inspect``."""
from __future__ import annotations

from . import options


def add_arguments(p) -> None:
    options.add_scene_args(p)
    options.add_settings_args(p)
    p.add_argument("--pixel", type=options.pixels, nargs="+", action="extend", metavar="X,Y",
                   help="pixel(s) to inspect as column,row (row 0 at the top), e.g. --pixel 160,200 40,150; each must "
                        "be inside the image and covered by geometry (default: the image centre). Put the scene "
                        "before --pixel")
    p.add_argument("--lobe", choices=("V", "T"), default="V",
                   help="lobe of the visibility V or of the shadowed diffuse transfer T = V max(0, n.w)/pi (default V)")
    p.add_argument("--color", choices=("ao", "shaded"), default="ao",
                   help="colour of the point cloud and of the image plane: ao (grey) or the shaded render "
                        "(default ao)")
    p.add_argument("--screenshot", metavar="FILE.png",
                   help="render the view off screen to this PNG and exit (default: open an interactive window)")
    p.add_argument("--window-size", type=_window_size, default=(1280, 800), metavar="WxH",
                   help="window / screenshot size in pixels (default 1280x800)")
    p.add_argument("--lobe-scale", type=float, default=1.0,
                   help="scale of the lobes (default 1: an open pixel's lobe is R long, at most 25%% of the "
                        "eye-target distance)")
    p.add_argument("--quiet", action="store_true", help="no status lines or compilation note")


def has_display() -> bool:
    """Whether a window can open: off Linux always; on Linux an X or Wayland display must be named, and
    PYVISTA_OFF_SCREEN must not force off-screen rendering."""
    import os
    import sys

    if os.environ.get("PYVISTA_OFF_SCREEN", "").lower() in ("1", "true", "yes"):
        return False
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _window_size(text: str) -> tuple[int, int]:
    import argparse

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x800, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"expected 16..8192 pixels per side, got {text!r}")
    return w, h


# ----------------------------------------------------------------------------------------------
# command
# ----------------------------------------------------------------------------------------------
def run(args) -> int:
    import math
    from pathlib import Path

    from ..errors import InputError
    from ..io import check_output_path
    from ..viz.inspect import build_plotter, check_pixels, inspect_data, screenshot

    if not (math.isfinite(args.lobe_scale) and args.lobe_scale > 0):
        raise InputError(f"--lobe-scale: expected a positive number, got {args.lobe_scale}")
    out = check_output_path(Path(args.screenshot), (".png",)) if args.screenshot else None
    options.check_threads(args.threads)
    options.require("inspect", "warp-sshao inspect")
    status = options.Status("inspect", 3, args.quiet)
    scene, camera, settings = options.load_inputs(args)
    if args.method is None and settings.method == "gbuffer":  # a scene's own default; inspect needs occlusion
        settings = settings.with_(method="sshao")
    pixels = [px for group in (args.pixel or []) for px in group]
    label = "--pixel" if pixels else "the default pixel (image centre)"
    pixels = pixels or [(camera.width // 2, camera.height // 2)]
    check_pixels(pixels, camera, label=label)
    if out is None and not has_display():
        raise InputError("inspect: no display to open a window on (DISPLAY is not set, or PYVISTA_OFF_SCREEN is); "
                         "add --screenshot FILE.png to render the view off screen, or run with a display")
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    status(f"rendering {settings.method} and the ray-traced truth ({settings.gt_rays} rays per pixel), "
           f"{camera.width}x{camera.height}")
    data = inspect_data(scene, camera, settings, device=device, pixels=pixels, pixel_label=label)
    status("building the 3D view (pyvista)")
    if out is not None:
        import pyvista as pv

        # VTK first tries an X server and logs a warning when there is none before rendering off screen
        with pv.vtk_verbosity("error"):
            pl = build_plotter(data, pixels, lobe=args.lobe, color=args.color, window_size=args.window_size,
                               off_screen=True, lobe_scale=args.lobe_scale)
            try:
                status(f"rendering the view to {out}")
                screenshot(pl, out)
            finally:
                pl.close()
        what = settings.method if data.gt is None or data.gt is data.method else f"{settings.method} vs gt"
        print(f"wrote {out} ({what} at pixel(s) "
              f"{' '.join(f'{i},{j}' for i, j in pixels)}; {'; '.join(data.ao_text(p) for p in pixels)})")
        return 0
    pl = build_plotter(data, pixels, lobe=args.lobe, color=args.color, window_size=args.window_size,
                       off_screen=False, interactive=True, lobe_scale=args.lobe_scale)
    for px in pixels:
        print(f"pixel {px[0]},{px[1]}: {data.ao_text(px)}")
    status("window open: left-click a surface or the image plane to inspect that pixel")
    pl.show(title=f"warp-sshao inspect {scene.name}")
    return 0
