"""``warp-sshao validate``: arguments and the run; the study itself is ``study.validate``."""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path

from ..settings import ESTIMATORS, SLICE_WALKS
from ..study.validate import README_BEGIN, README_END, slice_split
from . import options

FETCHES = "8,16,32,64"


def _splits() -> str:
    """The default budgets' slices x steps per slice walk, methods with the same ones together."""
    by: dict = {}
    for m in SLICE_WALKS:
        by.setdefault(", ".join(f"{a}x{b}" for a, b in (slice_split(int(f), m) for f in FETCHES.split(","))), []).append(m)
    return "; ".join(f"{' '.join(ms)} {splits}" for splits, ms in by.items())


def add_arguments(p) -> None:
    p.add_argument("scenes", nargs="*", default=["figure1", "corner"],
                   help="built-in scene names, scene .toml files or mesh files (default: figure1 corner)")
    p.add_argument("--out", default="out/val",
                   help="output folder, created with its parents, with the results store that a rerun resumes from "
                        "(default out/val)")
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
    p.add_argument("--fetches", default=FETCHES,
                   help="depth fetches per pixel of the slice walks (sshao_horizon, sshao_bitmask, gtao, vbao), "
                        "comma-separated: 2 x slices x steps, from each method's default slices, steps up to 16 "
                        f"first (default {FETCHES}: {_splits()})")
    p.add_argument("--gt-rays", type=int, dest="gt_rays", help="rays per pixel of the truth (default 256, --full 1024)")
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions per row, median reported (default 3)")
    p.add_argument("--readme", metavar="README.md",
                   help=f"replace the section between {README_BEGIN} and {README_END} in this file with the summary")
    p.add_argument("--camera", metavar="FILE.json", help="camera JSON used for every scene")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="kernel threads of each worker (--workers, --scheduler), 1..1024 (default 1; --temporal, "
                        "which runs in this process: all cores)")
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
    p.add_argument("--views", type=int,
                   help="a ring of N views about each scene's bounding-box centre at its camera's distance and "
                        "elevation (view 0 is the camera), 1..360 (default: the scene's [[camera]] list or camera; "
                        "--tune 4)")
    p.add_argument("--workers", type=int,
                   help="worker processes of the local Dask cluster, each with one kernel thread unless --threads "
                        "(default: the cores; 1 runs in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask cluster at this scheduler address (tcp://HOST:8786) instead; --out must "
                        "be on a file system its workers see at the same path (docs/study.md)")
    p.add_argument("--fresh", action="store_true",
                   help="discard the results store and truth images under --out and start over (default: resume, "
                        "computing only the cells the store lacks)")
    p.add_argument("--tune", action="store_true",
                   help="held-out tuning instead: a coordinate search of each method's free parameters on the even "
                        "views, reported on the odd ones; writes tune.csv, tune.md and report.md's section (docs/study.md)")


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
    from ..errors import InputError
    from ..io import check_output_folder
    from ..scene.camera import load_camera, ring_views
    from ..scene.files import BUILTIN_SCENES, load_scene
    from ..settings import INDIRECT_METHODS, RAY_TRACED, Settings
    from ..study.cluster import client_for
    from ..study.store import Store
    from ..study.validate import check_fetches, check_readme

    options.require("study", "warp-sshao validate")
    samples = _int_list(args.samples, "samples", 1, 4096)
    if args.temporal and args.indirect:
        raise InputError("--indirect: not with --temporal (the temporal study has no bounce)")
    if args.temporal:
        given = [f"--{k}" for k in ("tune", "views", "workers", "scheduler", "fresh") if getattr(args, k) not in (None, False)]
        if given:
            raise InputError(f"{given[0]}: does not apply to --temporal (one process, no results store)")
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
    views = args.views if args.views is not None else (4 if args.tune else None)
    if views is not None and not (2 if args.tune else 1) <= views <= 360:
        raise InputError(f"--views: expected {'2' if args.tune else '1'}..360 views"
                         + (" (--tune trains on the even views and tests on the odd)" if args.tune else "")
                         + f", got {views}")
    scheduler, workers = _cluster_options(args)
    out = Path(args.out)
    check_output_folder(out, "--out")
    if args.readme:
        check_readme(args.readme)
    options.check_threads(args.threads)
    camera_override = load_camera(args.camera) if args.camera else None
    study = []
    for spec in args.scenes:
        options.check_scene_memory(spec, (width, height))
        scene = load_scene(spec)
        cams = [(camera_override or c).with_size(width, height) for c in
                ([camera_override] if camera_override else scene.views)]
        if views is not None:
            lo, hi = scene.bounds()
            cams = ring_views(cams[0], 0.5 * (lo + hi), views)
        if spec not in BUILTIN_SCENES:  # the workers' current folder is not this one
            spec = str(Path(spec).expanduser().resolve())
        study.append((spec, scene, cams))
    device = options.init_warp(args.device, args.threads, quiet=args.quiet)
    with client_for(scheduler, workers, echo=_echo(args)) as client:  # an unreachable scheduler: nothing written
        made = [f for f in (out, *out.parents) if not f.exists()]
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"--out '{out}': cannot create the folder ({e.strerror})") from None
        try:
            store = Store(out, fresh=args.fresh)
            try:
                job = dict(methods=methods, samples=samples, fetches=fetches, bands=bands, width=width, height=height,
                           gt_rays=gt_rays, device=str(device), threads=args.threads or 1, client=client)
                return (_run_tune if args.tune else _run_study)(args, study, store, job)
            except KeyboardInterrupt as e:  # SIGINT, SIGTERM, SIGHUP: what is stored stays, and main says so
                e.kept = f"{len(store.keys())} finished cells are kept in {store.path}; the same command resumes"
                raise
            finally:
                store.close()
        except BaseException:
            for folder in made:  # created for this run: removed again while still empty
                with contextlib.suppress(OSError):
                    folder.rmdir()
            raise


def _cluster_options(args) -> tuple[str | None, int]:
    from ..errors import InputError
    from ..study.cluster import default_workers

    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers: the cluster at --scheduler has its own workers; give one of the two")
    if args.scheduler is not None and not args.scheduler.strip():
        raise InputError("--scheduler: expected a Dask scheduler address such as tcp://HOST:8786, got ''")
    workers = default_workers() if args.workers is None else args.workers
    if not 1 <= workers <= 1024:
        raise InputError(f"--workers: expected 1..1024 worker processes, got {workers}")
    return args.scheduler, workers


def _echo(args):
    return (lambda *a: None) if args.quiet else print


def _run_study(args, study, store, job) -> int:
    import numpy as np

    from ..io import atomic_output
    from ..settings import Settings
    from ..study.cluster import run_cells
    from ..study.store import load_truth
    from ..study.validate import (
        FILTERS,
        evaluate_claims,
        indirect_study,
        make_pareto_plots,
        make_plots,
        make_report,
        plan_cells,
        summary_markdown,
        update_readme,
        view_means,
        write_csv,
        write_grid,
    )

    out = store.folder
    distances = ["sphere", "volume"] if args.full else [Settings().distances]
    ranges = [True, False] if args.full else [True]
    cells, grid_keys = plan_cells(study, job["methods"], job["samples"], job["fetches"], job["bands"], list(FILTERS),
                                  distances, ranges, job["gt_rays"], args.repeat, job["device"], job["threads"], store)
    stored = len(cells) - len(set(c.key for c in cells) - store.keys())
    if stored and not args.quiet:
        print(f"resuming: {stored} of {len(cells)} rows are in {store.path} (--fresh starts over)")
    t = run_cells(cells, store, job["client"], progress=not args.quiet)
    if not args.quiet and t["cells"]:
        print(f"computed {t['truths']} truths and {t['cells']} cells in {t['truth_s'] + t['cell_s']:.1f} s "
              f"(last truth done after {t['truth_s']:.1f} s)")
    rows = store.rows([c.key for c in cells])
    write_csv(out / "results.csv", rows)
    summary = view_means(rows)
    claims = evaluate_claims(summary)
    threads = 1 if job["device"].startswith("cuda") else job["threads"]  # each worker's kernel threads
    plots = make_plots(summary, out) + make_pareto_plots(summary, out, threads)
    images = {}
    for name, (tkey, keys) in grid_keys.items():
        truth = load_truth(store.truth_path(tkey))
        grid = {"reference": truth["ref_rgb"], "gt (3 bands)": truth["gt_rgb"][3]}
        for m, key in keys.items():
            if store.image_path(key).is_file():
                with np.load(store.image_path(key)) as z:
                    grid[m] = z["rgb"]
        images[name] = write_grid(out / f"grid_{name}.png", grid, truth)
    width, height, gt_rays = job["width"], job["height"], job["gt_rays"]
    section = ""
    if args.indirect:  # in this process, not through the store: its truths are one-bounce traces
        cams = [(scene, cam) for _spec, scene, scene_cams in study for cam in scene_cams]
        section, claim = indirect_study(cams, job["methods"], gt_rays, job["device"], not args.quiet, out)
        claims.append(claim)
    report = make_report(rows, claims, plots, images, width, height, gt_rays, job["device"], summary=summary)
    if section:
        report += "\n" + section
    if (out / "tune.md").is_file():  # a --tune run's table in the same folder
        report += "\n" + (out / "tune.md").read_text()
    with atomic_output(out / "report.md") as tmp:
        Path(tmp).write_text(report)
    if args.readme:
        update_readme(Path(args.readme), summary_markdown(summary, claims, width, height, gt_rays, out))
    print(f"wrote {out / 'results.csv'} ({len(rows)} rows), {out / 'report.md'}, {len(plots)} plots, "
          f"{len(images)} image grids" + (f", {out / 'indirect.csv'}" if args.indirect else ""))
    for c in claims:
        print(f"  [{'PASS' if c['holds'] else 'FAIL'}] {c['claim']}: {c['measured']}")
    failed = [c for c in claims if not c["holds"]]
    if failed and args.strict:
        print(f"warp-sshao: {len(failed)} of {len(claims)} claims do not hold (--strict)", file=sys.stderr)
        return 3
    return 0


def _run_tune(args, study, store, job) -> int:
    from ..study.tune import tune

    result = tune(study, job, store, progress=not args.quiet, echo=_echo(args))
    print(f"wrote {store.folder / 'tune.csv'} ({len(result)} methods), {store.folder / 'tune.md'}, "
          f"{store.folder / 'report.md'}")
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
