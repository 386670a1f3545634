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
                   help="scale of the lobes (default 1: an open pixel's lobe is 0.4 R long, at most 10%% of the "
                        "eye-target distance)")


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
    from ..errors import InputError
    from ..viz.inspect import build_plotter, check_pixels, inspect_data, screenshot
    import math
    from pathlib import Path

    from ..io import check_output_path

    if not (math.isfinite(args.lobe_scale) and args.lobe_scale > 0):
        raise InputError(f"--lobe-scale: expected a positive number, got {args.lobe_scale}")
    out = check_output_path(Path(args.screenshot), (".png",)) if args.screenshot else None
    options.check_threads(args.threads)
    scene, camera, settings = options.load_inputs(args)
    if args.method is None and settings.method == "gbuffer":  # a scene's own default; inspect needs occlusion
        settings = settings.with_(method="sshao")
    pixels = [px for group in (args.pixel or []) for px in group]
    label = "--pixel" if pixels else "the default pixel (image centre)"
    pixels = pixels or [(camera.width // 2, camera.height // 2)]
    check_pixels(pixels, camera, label=label)
    device = options.init_warp(args.device, args.threads)
    data = inspect_data(scene, camera, settings, device=device, pixels=pixels, pixel_label=label)
    if out is not None:
        pl = build_plotter(data, pixels, lobe=args.lobe, color=args.color, window_size=args.window_size,
                           off_screen=True, lobe_scale=args.lobe_scale)
        try:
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
    pl.show(title=f"warp-sshao inspect {scene.name}")
    return 0
