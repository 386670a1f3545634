"""``warp-sshao validate``: arguments and the run; the study itself is ``study.validate``."""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path

from ..study.validate import ESTIMATORS, README_BEGIN, README_END
from . import options


def add_arguments(p) -> None:
    p.add_argument("scenes", nargs="*", default=["figure1", "corner"],
                   help="built-in scene names, scene .toml files or mesh files (default: figure1 corner)")
    p.add_argument("--out", default="out/val", help="output folder, created with its parents (default out/val)")
    p.add_argument("--full", action="store_true",
                   help="the complete sweep: 320x240, 1024 truth rays, "
                        "both sample distances, range check on/off")
    p.add_argument("--width", type=int, help=f"image width, 1..{options.MAX_SIDE} (default 160, --full 320)")
    p.add_argument("--height", type=int, help=f"image height, 1..{options.MAX_SIDE} (default 120, --full 240)")
    p.add_argument("--samples", default="4,8,16,32", help="comma-separated sample counts (default 4,8,16,32)")
    p.add_argument("--bands", default="1,2,3,4", help="comma-separated band counts (default 1,2,3,4)")
    p.add_argument("--methods", default=",".join(ESTIMATORS),
                   help="comma-separated methods: ssao, ssdo, sshao (the paper's point estimator), sshao_horizon, "
                        "sshao_bitmask, gtao, vbao (default: all)")
    p.add_argument("--fetches", default="8,16,32,64",
                   help="depth fetches per pixel of the slice walks (sshao_horizon, sshao_bitmask, gtao, vbao), "
                        "comma-separated: 2 x slices x steps, steps up to 16 first (default 8,16,32,64: 1x4, 1x8, "
                        "1x16, 2x16)")
    p.add_argument("--gt-rays", type=int, dest="gt_rays", help="rays per pixel of the truth (default 256, --full 1024)")
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions per row, median reported (default 3)")
    p.add_argument("--readme", metavar="README.md",
                   help=f"replace the section between {README_BEGIN} and {README_END} in this file with the summary")
    p.add_argument("--camera", metavar="FILE.json", help="camera JSON used for every scene")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None, help=options.THREADS_HELP)
    p.add_argument("--strict", action="store_true", help="exit with status 3 when a claim does not hold")
    p.add_argument("--quiet", action="store_true", help="no progress bars or compilation note")
    p.add_argument("--temporal", action="store_true",
                   help="the temporal study instead: an orbit of each scene (default: dynamic) with a ray-traced truth "
                        "per frame, the first --samples count per frame with histories 1, 4, 16, 64 against single "
                        "frames, the ghosting in the recently-moved mask, and a still camera's convergence; writes "
                        "temporal.csv, temporal.md and a plot")
    p.add_argument("--indirect", action="store_true",
                   help="also the one-bounce error split: each screen-space bounce (ssdo, sshao*, vbao among --methods, "
                        "at its defaults with --indirect) against the ray-traced full and on-screen one-bounce truths; "
                        "writes indirect.csv and a section of report.md")
    p.add_argument("--frames", type=int, default=24, help="--temporal: frames of the orbit, 2..3600 (default 24)")


def _int_list(text: str, name: str, lo: int, hi: int) -> list[int]:
    from ..errors import InputError

    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or any(not lo <= v <= hi for v in vals):
        raise InputError(f"--{name}: expected comma-separated whole numbers in [{lo}, {hi}], got {text!r}")
    return vals


def run(args) -> int:
    from tqdm import tqdm

    from ..errors import InputError
    from ..io import check_output_folder
    from ..runtime.parallel import tile_count
    from ..scene.camera import load_camera
    from ..scene.files import load_scene
    from ..settings import INDIRECT_METHODS, RAY_TRACED, Settings
    from ..study.validate import (
        FILTERS,
        SLICE_WALKS,
        band_limit_row,
        check_fetches,
        check_readme,
        evaluate_claims,
        evaluate_row,
        indirect_study,
        make_pareto_plots,
        make_plots,
        make_report,
        slice_split,
        summary_markdown,
        trace_truth,
        update_readme,
        write_csv,
        write_grid,
    )

    options.require("study", "warp-sshao validate")
    samples = _int_list(args.samples, "samples", 1, 4096)
    if args.temporal and args.indirect:
        raise InputError("--indirect: not with --temporal (the temporal study has no bounce)")
    if args.temporal:
        return _run_temporal(args, samples[0])
    bands = _int_list(args.bands, "bands", 1, 4)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in ESTIMATORS]
    if not methods or bad:
        raise InputError(f"--methods: expected a comma-separated list of {', '.join(ESTIMATORS)}, got {args.methods!r}")
    if args.indirect and not any(ESTIMATORS[m][0] in INDIRECT_METHODS and ESTIMATORS[m][0] not in RAY_TRACED
                                 for m in methods):
        raise InputError(f"--indirect: --methods {args.methods!r} has no screen-space bounce "
                         f"(expected one of ssdo, sshao, sshao_horizon, sshao_bitmask, vbao)")
    fetches = _int_list(args.fetches, "fetches", 2, 2048)
    check_fetches(fetches)
    if not 1 <= args.repeat <= 100:
        raise InputError(f"--repeat: expected 1..100, got {args.repeat}")
    width = args.width or (320 if args.full else 160)
    height = args.height or (240 if args.full else 120)
    for key, v in (("width", width), ("height", height)):
        options.check_side(key, v)
    gt_rays = args.gt_rays or (1024 if args.full else 256)
    Settings(gt_rays=gt_rays)  # validates
    out = Path(args.out)
    check_output_folder(out, "--out")
    if args.readme:
        check_readme(args.readme)
    options.check_threads(args.threads)
    camera_override = load_camera(args.camera) if args.camera else None
    scenes = []
    for s in args.scenes:
        options.check_scene_memory(s, (width, height))
        scenes.append(load_scene(s))
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    made = [f for f in (out, *out.parents) if not f.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out '{out}': cannot create the folder ({e.strerror})") from None

    try:
        filters = list(FILTERS)
        distances = ["sphere", "volume"] if args.full else [Settings().distances]
        ranges = [True, False] if args.full else [True]
        rows, grids = [], {}
        for scene in scenes:
            cam = (camera_override or scene.camera).with_size(width, height)
            truth = trace_truth(scene, cam, gt_rays, device, progress=not args.quiet)
            grid = {"reference": truth["ref_rgb"], "gt (3 bands)": truth["gt_rgb"][3]}
            # blur == on and lowpass == off for the methods without SH vectors: those rows would repeat
            # (n: samples of a point method, depth fetches of a slice walk)
            combos = [(m, n, b, f, d, r) for m in methods for n in (fetches if m in SLICE_WALKS else samples)
                      for b in bands for f in filters for d in distances for r in ranges
                      if m.startswith("sshao") or f in ("on", "off")]
            for m, n, b, f, d, r in tqdm(combos, desc=f"validate {scene.name}", disable=args.quiet, leave=False):
                method, visibility = ESTIMATORS[m]
                walk = dict(zip(("slices", "steps"), slice_split(n))) if m in SLICE_WALKS else {}
                settings = Settings(method=method, visibility=visibility, samples=16 if walk else n, bands=b, distances=d,
                                    range_check=r, seed=0, **walk, **{k: v for k, v in FILTERS[f].items() if v is not None})
                row, res = evaluate_row(scene, cam, settings, truth, device, args.repeat)
                row.update(scene=scene.name, method=m, samples="-" if walk else n, bands=b, filter=f, distances=d,
                           range_check=r, visibility=visibility, slices=walk.get("slices", "-"),
                           steps=walk.get("steps", "-"), fetches=n)
                rows.append(row)
                if n == 16 and b == 3 and f == "on" and r and d == Settings().distances:
                    grid[m] = res.rgb.numpy()
            grids[scene.name] = (grid, truth)
            for b in bands:  # the band-limiting error itself: gt shaded with b bands vs the reference
                e = band_limit_row(truth, b)
                e.update(scene=scene.name, method=f"gt{b}", samples=gt_rays, bands=b, filter="-",
                         distances="-", range_check="-", visibility="-", slices="-", steps="-", fetches="-")
                rows.append(e)
        write_csv(out / "results.csv", rows)
        claims = evaluate_claims(rows)
        plots = make_plots(rows, out) + make_pareto_plots(rows, out, tile_count(device))
        images = {name: write_grid(out / f"grid_{name}.png", grid, truth) for name, (grid, truth) in grids.items()}
        if args.indirect:
            cams = [(scene, (camera_override or scene.camera).with_size(width, height)) for scene in scenes]
            section, claim = indirect_study(cams, methods, gt_rays, device, not args.quiet, out)
            claims.append(claim)
        report = make_report(rows, claims, plots, images, width, height, gt_rays, str(device))
        if args.indirect:
            report += "\n" + section
        (out / "report.md").write_text(report)
        if args.readme:
            update_readme(Path(args.readme), summary_markdown(rows, claims, width, height, gt_rays, out))
        print(f"wrote {out / 'results.csv'} ({len(rows)} rows), {out / 'report.md'}, {len(plots)} plots, "
              f"{len(images)} image grids" + (f", {out / 'indirect.csv'}" if args.indirect else ""))
        for c in claims:
            print(f"  [{'PASS' if c['holds'] else 'FAIL'}] {c['claim']}: {c['measured']}")
    except BaseException:
        for folder in made:  # created for this run: removed again while still empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    failed = [c for c in claims if not c["holds"]]
    if failed and args.strict:
        print(f"warp-sshao: {len(failed)} of {len(claims)} claims do not hold (--strict)", file=sys.stderr)
        return 3
    return 0


def _run_temporal(args, samples: int) -> int:
    from ..errors import InputError
    from ..scene.camera import load_camera
    from ..scene.files import load_scene
    from ..settings import DEFAULT_HISTORY, Settings
    from ..study.temporal import evaluate_claims, make_plot, make_report, run_study, write_csv

    if not 2 <= args.frames <= 3600:
        raise InputError(f"--frames: expected 2..3600, got {args.frames}")
    width, height = args.width or 160, args.height or 120
    for key, v in (("width", width), ("height", height)):
        if not 1 <= v <= 4096:
            raise InputError(f"--{key}: expected 1..4096 pixels, got {v}")
    gt_rays = args.gt_rays or 256
    Settings(gt_rays=gt_rays)  # validates
    names = args.scenes if args.scenes != ["figure1", "corner"] else ["dynamic"]
    scenes = [load_scene(s) for s in names]
    camera_override = load_camera(args.camera) if args.camera else None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out '{out}' exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out '{out}': cannot create the folder ({e.strerror})") from None
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    for scene in scenes:
        cam = (camera_override or scene.camera).with_size(width, height)
        rows, info = run_study(scene, cam, samples, args.frames, 24.0, gt_rays, device, not args.quiet, DEFAULT_HISTORY)
        claims = evaluate_claims(rows, info)
        plot = make_plot(rows, out, scene.name)
        write_csv(out / f"temporal_{scene.name}.csv", rows)
        (out / f"temporal_{scene.name}.md").write_text(
            make_report(scene.name, rows, claims, plot, info, width, height, gt_rays, args.frames, str(device)))
        print(f"wrote {out / f'temporal_{scene.name}.csv'} ({len(rows)} rows), {out / f'temporal_{scene.name}.md'}, "
              f"{out / plot}")
        for c in claims:
            print(f"  [{'PASS' if c['holds'] else 'FAIL'}] {c['claim']}: {c['measured']}")
    return 0
