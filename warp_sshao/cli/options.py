"""What the commands share: scene and settings arguments, loading and validating the inputs before
any work, the memory guard and Warp's start-up."""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import fields

from ..errors import InputError
from ..settings import DISTANCES, MAX_SIDE, METHODS, VISIBILITIES, Settings, default_text

DEFAULT_SCENE = "figure1"
# Per pixel the render keeps ~40 float32 buffers (G-buffer, SH vectors before and after filtering),
# and the buffer pool (buffers.py) keeps released ones for the next frame; measured peak ~660 B/px
# (sshao, bitmask visibility, 4 bands, EXR output, 1024x1024: 868 MiB resident against 206 MiB at
# 64x64; the exit layer's 16 B/px rows included), plus a margin.
BYTES_PER_PIXEL = 750
BYTES_PER_GIF_PIXEL = 4  # --orbit keeps every frame: RGB uint8 + its palette image
# Geometry, from peak RSS of `render INPUT --width 64 --height 48` on CPU (tools/memory_check.py):
# loading a mesh file (the loader's arrays, welding, crease normals) peaked at 465-600 B per triangle
# (binary PLY grids of 0.1M, 1M, 5M triangles: 276, 781, 3372 MiB; the same 0.3M mesh as PLY, OBJ,
# OFF, GLB 342-347 MiB, as STL with 3 vertices per triangle 404 MiB: ~76 B per vertex); building a
# shape 195-220 B per triangle (2M-4M triangles), 320 with a transform. A built mesh keeps ~60 B per
# triangle, and the render (flattened copies, device arrays) needs ~RENDER_BYTES_PER_TRIANGLE more.
FILE_BYTES_PER_TRIANGLE = 700
FILE_BYTES_PER_VERTEX = 100
SHAPE_BYTES_PER_TRIANGLE = 240
MOVED_SHAPE_BYTES_PER_TRIANGLE = 360
KEPT_BYTES_PER_TRIANGLE = 60
RENDER_BYTES_PER_TRIANGLE = 200
# what the process holds before any geometry or image: Python, numpy, Warp and its loaded kernels
# (196-203 MiB measured for corner, figure1, spheres), and the USD library once loaded (bunny, 12k
# triangles from a .usd: 281 MiB)
BASE_BYTES = 230 << 20
USD_LIBRARY_BYTES = 100 << 20


def one_line(text) -> str:
    """`text` with control characters (a newline in a file name) written as escapes, so that a
    message stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


# the optional extras of pyproject.toml: extra -> the modules it installs
EXTRAS = {"inspect": ("pyvista",), "usd": ("pxr",),
          "study": ("matplotlib", "skimage", "flip_evaluator", "dask", "distributed")}


def require(extra: str, what: str) -> None:
    """InputError (one line, exit 2) naming the extra to install when a module of `extra` is missing."""
    import importlib.util

    missing = [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(f"{what} needs the '{extra}' extra ({', '.join(missing)} not installed): "
                         f"pip install 'warp-sshao[{extra}]'")


def float_or_inf(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'inf', got {text!r}") from None
    return v


def pixels(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split():
        try:
            x, y = (int(v) for v in part.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected pixel as X,Y (column,row), got {part!r}") from None
        out.append((x, y))
    return out


THREADS_HELP = ("CPU worker threads, 1..1024 (default: the environment variable WARP_SSHAO_THREADS if set, "
                "else all cores this process may use)")


def add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", nargs="?", default=DEFAULT_SCENE,
                   help=f"built-in scene name (see 'warp-sshao scenes'), scene .toml, or mesh file "
                        f"(PLY/OBJ/STL/GLB/OFF/USD) (default: {DEFAULT_SCENE})")
    p.add_argument("--camera", metavar="FILE.json", help="camera JSON overriding the scene's camera")
    p.add_argument("--up", choices=("x", "y", "z"), default=None,
                   help="mesh file only: its up axis, turned to +Y (default y; a USD file is first turned by its "
                        "stage's upAxis)")
    p.add_argument("--ground", action=argparse.BooleanOptionalAction, default=None,
                   help="mesh file only: stand it on a ground plane for its contact shadows (default: on)")
    p.add_argument("--width", type=int, help=f"image width in pixels, 1..{MAX_SIDE} (default: the camera's, 320)")
    p.add_argument("--height", type=int, help=f"image height in pixels, 1..{MAX_SIDE} (default: the camera's, 240)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None, help=THREADS_HELP)


def add_settings_args(p: argparse.ArgumentParser, method_default: str | None = "sshao") -> None:
    d = Settings()
    if method_default is not None:
        p.add_argument("--method", choices=METHODS, default=None,
                       help="; ".join(f"{k}: {v}" for k, v in METHODS.items())
                            + f" (default: the scene's, else {method_default})")
    p.add_argument("--samples", type=int, help=f"screen-space samples per pixel N, 1..4096 (default {d.samples}); cost ~N")
    p.add_argument("--bands", type=int, help=f"SH bands L, 1..4 (default {d.bands}); 1 = plain AO")
    p.add_argument("--radius", type=float_or_inf,
                   help="occlusion radius R in world units, > 0 or inf (default: the scene's, else 10%% of its "
                        "bounding-box diagonal)")
    p.add_argument("--seed", type=int, help=f"pattern and ray seed, >= 0 (default {d.seed})")
    p.add_argument("--distances", choices=DISTANCES,
                   help=f"sample points uniform in the hemisphere's volume (the paper) or on its sphere of "
                        f"radius R (default {d.distances})")
    p.add_argument("--no-range-check", dest="range_check", action="store_false", default=None,
                   help="count occluders more than R in front of the pixel too (default: range check on)")
    p.add_argument("--no-interleave", dest="interleave", action="store_false", default=None,
                   help="every pixel uses the same direction set (default: 4x4 interleaved pattern)")
    p.add_argument("--no-exit-layer", dest="exit_layer", action="store_false", default=None,
                   help="bitmask occluders get the fixed --thickness everywhere, gtao no thin-occluder "
                        "compensation (default: closed surfaces as thick as the exit layer says)")
    p.add_argument("--no-deinterleave", dest="deinterleave", action="store_false", default=None,
                   help="skip the geometry-aware 4x4 blur (default: on)")
    p.add_argument("--lowpass", dest="lowpass_sigma_deg", type=float,
                   help=f"SH Gaussian low-pass std. dev. in degrees, 0..90, 0 = off "
                        f"(default {default_text('lowpass_sigma_deg')})")
    p.add_argument("--gt-rays", dest="gt_rays", type=int,
                   help=f"rays per pixel of the ray-traced truth, 1..65536 (default {d.gt_rays})")
    p.add_argument("--indirect", dest="indirect", action="store_const", const="on", default=None,
                   help="add one bounce of indirect light (ssdo, sshao, vbao, gt, reference); the EXR gets "
                        "direct.* and indirect.* beside R,G,B = their sum")
    p.add_argument("--onscreen-emitters", dest="onscreen_emitters", action="store_true",
                   help="with --indirect and --method gt or reference: only senders the camera sees count "
                        "(the best any screen-space bounce can do)")
    p.add_argument("--visibility", choices=VISIBILITIES,
                   help=f"SSSHO's visibility: point samples (the paper), per-slice horizons or a 32-sector bitmask "
                        f"per slice (default {d.visibility})")
    p.add_argument("--slices", type=int, help=f"slices per pixel of gtao, vbao, horizon/bitmask sshao, 1..64 "
                                              f"(default {default_text('slices')}); cost ~slices x steps")
    p.add_argument("--steps", type=int, help=f"depth fetches per slice and side, 1..256 (default {default_text('steps')})")
    p.add_argument("--thickness", help=f"bitmask occluder thickness, gtao's thin-occluder bound: world units, or a "
                                       f"multiple of R as '0.5R' (default {default_text('thickness')})")
    p.add_argument("--falloff", type=float, help=f"horizon falloff over the outer fraction of R, 0..1, 0 = hard cut "
                                                 f"(default {d.falloff})")


def check_side(key: str, v: int | None) -> None:
    """--width / --height: 1..MAX_SIDE pixels (None: not given)."""
    if v is not None and not 1 <= v <= MAX_SIDE:
        raise InputError(f"--{key}: expected 1..{MAX_SIDE} pixels, got {v}")


def settings_from_args(args, base: Settings) -> Settings:
    """`base` with every setting given on the command line (each flag's dest is its field's name)."""
    changes = {f.name: getattr(args, f.name) for f in fields(Settings) if getattr(args, f.name, None) is not None}
    if getattr(args, "onscreen_emitters", False):
        if changes.get("indirect", base.indirect) == "off":
            raise InputError("--onscreen-emitters: needs --indirect (or indirect on in the scene's [render])")
        changes["indirect"] = "onscreen"
    return base.with_(**changes)


def load_inputs(args, frames: int = 1):
    """Scene, camera and settings from the command line, all validated before any work starts; the
    memory the scene's declared sizes need is checked before its meshes are built. `frames`: images
    kept in memory at once (--orbit)."""
    from ..scene.camera import load_camera
    from ..scene.files import load_scene
    from ..settings import settings_from_dict

    for key in ("width", "height"):
        check_side(key, getattr(args, key, None))
    camera = load_camera(args.camera) if getattr(args, "camera", None) is not None else None
    # the command line's own settings, before the scene loads (which may name the method and the bounce)
    early = Settings(method="gt", indirect="on") if getattr(args, "onscreen_emitters", False) else Settings()
    settings_from_args(args, early)
    size = (args.width or (camera.width if camera else None), args.height or (camera.height if camera else None))
    check_scene_memory(args.scene, size, frames)
    scene = load_scene(args.scene, up=getattr(args, "up", None), ground=getattr(args, "ground", None))
    camera = camera or scene.camera
    if args.width or args.height:
        camera = camera.with_size(args.width, args.height)
    base = settings_from_dict(scene.settings, f"scene '{scene.source}'") if scene.settings else Settings()
    settings = settings_from_args(args, base)
    check_radius_precision(scene, camera, settings)
    px = camera.width * camera.height
    what = f"{camera.width}x{camera.height}" + (f" x {frames} frames" if frames > 1 else "")
    check_memory(px, scene.n_triangles, what, extra_bytes=px * frames * BYTES_PER_GIF_PIXEL if frames > 1 else 0)
    return scene, camera, settings


RADIUS_STEPS = 128  # least radius, in float32 steps at the scene's coordinates


def check_radius_precision(scene, camera, settings) -> None:
    """Refuse an occlusion radius below what float32 resolves where the scene lies. Measured (64x48,
    16 samples, ao on covered pixels, where the truth is 1): at 2e-5 of figure1's coordinates (21
    float32 steps) ao min 0.9896 = that of R = 0.01; at 1e-6 (2 steps) ao min 0.888. Sub-pixel radii
    themselves are exact (corner, R from 1e-4 to 1e-2, 0.0014 to 0.14 pixels: ao = 1.0000)."""
    import math

    import numpy as np

    from ..settings import resolve_radius

    lo, hi = scene.bounds()
    radius = resolve_radius(settings, float(np.linalg.norm(hi - lo)), (scene.settings or {}).get("radius"))
    if not math.isfinite(radius) or not scene.n_triangles:
        return
    reach = float(max(np.abs(lo).max(), np.abs(hi).max(), np.abs(np.asarray(camera.eye)).max()))
    step = float(np.spacing(np.float32(reach)))
    if radius < RADIUS_STEPS * step:
        raise InputError(f"setting 'radius': {radius:.3g} is below what float32 resolves at this scene's coordinates "
                         f"(up to {reach:.3g}: steps of {step:.3g}); expected at least {RADIUS_STEPS * step:.3g} "
                         f"({RADIUS_STEPS} steps)")


def estimate_peak_bytes(declared, pixels: int, frames: int = 1) -> int:
    """Peak resident bytes of a render from the scene's declared meshes (``files.declared_meshes``):
    the meshes built one after another (each keeps ~KEPT_BYTES_PER_TRIANGLE, the one being built
    needs its loader's peak), or the render of all of them, whichever is larger; plus the image."""
    kept = sum(m.triangles for m in declared) * KEPT_BYTES_PER_TRIANGLE
    build = max((_build_bytes(m) - m.triangles * KEPT_BYTES_PER_TRIANGLE for m in declared), default=0)
    render = sum(m.triangles for m in declared) * (KEPT_BYTES_PER_TRIANGLE + RENDER_BYTES_PER_TRIANGLE)
    image = pixels * BYTES_PER_PIXEL + (pixels * frames * BYTES_PER_GIF_PIXEL if frames > 1 else 0)
    usd = USD_LIBRARY_BYTES if any(m.suffix in (".usd", ".usda", ".usdc", ".usdz") for m in declared) else 0
    return BASE_BYTES + usd + max(kept + build, render) + image


def _build_bytes(m) -> int:
    if m.kind == "file":  # a transform adds the shapes' difference: float64 copies of the arrays
        moved = m.triangles * (MOVED_SHAPE_BYTES_PER_TRIANGLE - SHAPE_BYTES_PER_TRIANGLE) if m.moved else 0
        per_element = m.triangles * FILE_BYTES_PER_TRIANGLE + m.vertices * FILE_BYTES_PER_VERTEX + moved
        return max(per_element, m.file_bytes)  # the loaders hold the whole file
    return m.triangles * (MOVED_SHAPE_BYTES_PER_TRIANGLE if m.moved else SHAPE_BYTES_PER_TRIANGLE)


def check_scene_memory(spec, size: tuple[int | None, int | None], frames: int = 1) -> None:
    """Refuse a scene whose declared meshes (shape parameters, mesh file headers) and image need more
    than 80% of the memory this process can still get, before anything is built."""
    from ..scene.files import DEFAULT_HEIGHT, DEFAULT_WIDTH, declared_meshes

    declared = declared_meshes(spec)
    if declared is None:
        return
    width, height = size[0] or DEFAULT_WIDTH, size[1] or DEFAULT_HEIGHT
    need = estimate_peak_bytes(declared, width * height, frames) - _resident_bytes()
    avail = available_memory()
    if avail is not None and need > 0.8 * avail:
        tris = sum(m.triangles for m in declared)
        frames_text = f" x {frames} frames" if frames > 1 else ""
        raise InputError(f"scene '{spec}': image size {width}x{height}{frames_text} with {tris} triangles (as "
                         f"declared) needs about {need / 2**30:.1f} GiB, more than 80% of the {avail / 2**30:.1f} GiB "
                         f"available; use fewer or smaller meshes (shape segments, subdivisions) or a smaller "
                         f"--width/--height")


def _resident_bytes() -> int:
    """This process's resident memory now (already counted out of MemAvailable)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def available_memory() -> int | None:
    """Bytes the process can still allocate: the least of Linux's MemAvailable (free plus reclaimable
    page cache; else the free physical pages, which ignore the cache and would refuse renders that
    fit), the address space left under `ulimit -v` and the room left under a cgroup memory limit."""
    limits = [_meminfo_available(), _address_space_left(), _cgroup_left()]
    limits = [v for v in limits if v is not None]
    return min(limits) if limits else None



def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return None


def _address_space_left() -> int | None:
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft == resource.RLIM_INFINITY:
            return None
        with open("/proc/self/statm") as fh:
            used = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        return max(0, soft - used)
    except (ImportError, OSError, ValueError, IndexError):
        return None


def _cgroup_left() -> int | None:
    try:
        with open("/sys/fs/cgroup/memory.max") as fh:
            limit = fh.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as fh:
            return max(0, int(limit) - int(fh.read().strip()))
    except (OSError, ValueError):
        return None


def check_memory(pixels: int, triangles: int, what: str, extra_bytes: int = 0) -> None:
    """The render's own memory once the scene is built (its meshes are resident already)."""
    need = pixels * BYTES_PER_PIXEL + triangles * RENDER_BYTES_PER_TRIANGLE + extra_bytes
    avail = available_memory()
    if avail is None:  # pragma: no cover
        return
    if need > 0.8 * avail:
        raise InputError(f"image size {what} with {triangles} triangles needs about {need / 2**30:.1f} GiB, "
                         f"more than 80% of the {avail / 2**30:.1f} GiB available; use a smaller --width/--height")


def _init_capturing_stderr(wp) -> str:
    """``wp.init()`` with its native stderr captured; returns it (Warp's "Warp CUDA warning: Could
    not find or load the NVIDIA CUDA driver" line, which would otherwise break the one-line-error
    contract on machines without CUDA)."""
    from ..errors import capture_native_stderr

    with capture_native_stderr() as said:
        wp.init()
    return said.text


def check_threads(threads: int | None) -> None:
    """--threads and WARP_SSHAO_THREADS (refused when bad even with --threads given), without
    importing Warp."""
    from ..settings import MAX_THREADS, threads_from_env

    if threads is not None and not 1 <= threads <= MAX_THREADS:
        raise InputError(f"--threads: expected a whole number >= 1 (at most {MAX_THREADS}), got {threads}")
    threads_from_env()


class Status:
    """Progress of a long command as numbered lines on stderr ("warp-sshao bench [2/7] sampling
    kernels"), each with the seconds the previous step took. Like the progress bars, only on a
    terminal (a pipe or a log gets the results and the one-line errors alone) and not when `quiet`."""

    def __init__(self, command: str, steps: int, quiet: bool = False):
        import time

        self.command, self.steps, self.step = command, steps, 0
        self.quiet = quiet or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
        self._clock = time.perf_counter
        self._t = self._clock()

    def __call__(self, what: str) -> None:
        self.step += 1
        if not self.quiet:
            now = self._clock()
            took = f" (previous step {now - self._t:.1f} s)" if self.step > 1 else ""
            print(f"warp-sshao {self.command} [{self.step}/{self.steps}] {what}{took}", file=sys.stderr, flush=True)
            self._t = now


COMPILE_NOTE = "warp-sshao: compiling kernels, once per machine: ~20 s"


def announce_compilation(quiet: bool = False) -> None:
    """Say once on stderr, before the first kernel module that the cache lacks compiles, why this run
    waits (a first run compiles each method's kernels for 10-25 s)."""
    from ..runtime.parallel import on_first_compile

    def note() -> None:
        print(COMPILE_NOTE, file=sys.stderr, flush=True)

    on_first_compile(None if quiet else note)


def init_warp(device: str | None, threads: int | None, quiet: bool = False):
    check_threads(threads)
    import warp as wp

    from ..runtime.parallel import cpu_lanes, quiet_warp

    quiet_warp()  # the CLI owns the terminal
    cpu_lanes()  # a bad WARP_SSHAO_LANES fails here, before any work
    announce_compilation(quiet)
    captured = _init_capturing_stderr(wp)
    wants_cuda = device is not None and str(device).startswith("cuda")
    if threads is not None:
        from ..runtime.parallel import set_threads
        set_threads(threads)
    if device is None:  # CPU fallback is the expected case: Warp's "no CUDA driver" line is noise
        return wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    avail = ", ".join(str(d) for d in wp.get_devices())
    why = " ".join(captured.replace("Warp CUDA warning:", "").split())
    if wants_cuda and not wp.is_cuda_available():  # asking Warp for it would print its raw CUDA errors
        raise InputError(f"--device '{device}': no CUDA device is usable on this machine"
                         + (f" ({why})" if why else "") + f"; available: {avail}")
    try:
        dev = wp.get_device(device)
    except Exception:
        raise InputError(f"--device: unknown Warp device '{device}' (available: {avail})"
                         + (f"; Warp said: {why}" if wants_cuda and why else "")) from None
    if wants_cuda and captured:  # CUDA was asked for: pass on what Warp had to say about it
        sys.stderr.write(captured)
    return dev

