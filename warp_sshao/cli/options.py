"""What the commands share: scene and settings arguments, loading and validating the inputs before
any work, the memory guard and Warp's start-up."""
from __future__ import annotations

import argparse
from dataclasses import fields
import os
import sys

from ..errors import InputError
from ..settings import DISTANCES, MAX_SIDE, METHODS, VISIBILITIES, Settings

DEFAULT_SCENE = "figure1"
# Per pixel the render keeps ~40 float32 buffers (G-buffer, SH vectors before and after filtering),
# and the buffer pool (buffers.py) keeps released ones for the next frame; measured peak ~580 B/px
# (sshao, 4 bands, EXR output, 1024x1024: 808 MB resident against 203 MB at 64x64), plus a margin.
BYTES_PER_PIXEL = 750
BYTES_PER_GIF_PIXEL = 4  # --orbit keeps every frame: RGB uint8 + its palette image


# the optional extras of pyproject.toml: extra -> the modules it installs
EXTRAS = {"inspect": ("pyvista",), "usd": ("pxr",), "study": ("matplotlib", "skimage", "flip_evaluator")}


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
    p.add_argument("--threads", type=int, default=None, help="CPU worker threads (default: all cores)")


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
    p.add_argument("--no-deinterleave", dest="deinterleave", action="store_false", default=None,
                   help="skip the geometry-aware 4x4 blur (default: on)")
    p.add_argument("--lowpass", dest="lowpass_sigma_deg", type=float,
                   help=f"SH Gaussian low-pass std. dev. in degrees, 0..90, 0 = off (default {d.lowpass_sigma_deg})")
    p.add_argument("--gt-rays", dest="gt_rays", type=int,
                   help=f"rays per pixel of the ray-traced truth, 1..65536 (default {d.gt_rays})")
    p.add_argument("--visibility", choices=VISIBILITIES,
                   help=f"SSSHO's visibility: point samples (the paper), per-slice horizons or a 32-sector bitmask "
                        f"per slice (default {d.visibility})")
    p.add_argument("--slices", type=int, help=f"slices per pixel of gtao, vbao, horizon/bitmask sshao, 1..64 "
                                              f"(default {d.slices}); cost ~slices x steps")
    p.add_argument("--steps", type=int, help=f"depth fetches per slice and side, 1..256 (default {d.steps})")
    p.add_argument("--thickness", help=f"bitmask occluder thickness: world units, or a multiple of R as '0.5R' "
                                       f"(default {d.thickness})")
    p.add_argument("--falloff", type=float, help=f"horizon falloff over the outer fraction of R, 0..1, 0 = hard cut "
                                                 f"(default {d.falloff})")


def check_side(key: str, v: int | None) -> None:
    """--width / --height: 1..MAX_SIDE pixels (None: not given)."""
    if v is not None and not 1 <= v <= MAX_SIDE:
        raise InputError(f"--{key}: expected 1..{MAX_SIDE} pixels, got {v}")


def settings_from_args(args, base: Settings) -> Settings:
    """`base` with every setting given on the command line (each flag's dest is its field's name)."""
    changes = {f.name: getattr(args, f.name) for f in fields(Settings) if getattr(args, f.name, None) is not None}
    return base.with_(**changes)


def load_inputs(args):
    """Scene, camera and settings from the command line, all validated before any work starts."""
    from ..scene.camera import load_camera
    from ..scene.files import load_scene
    from ..settings import settings_from_dict

    for key in ("width", "height"):
        check_side(key, getattr(args, key, None))
    scene = load_scene(args.scene, up=getattr(args, "up", None), ground=getattr(args, "ground", None))
    camera = load_camera(args.camera) if getattr(args, "camera", None) else scene.camera
    if args.width or args.height:
        camera = camera.with_size(args.width, args.height)
    base = settings_from_dict(scene.settings, f"scene '{scene.source}'") if scene.settings else Settings()
    settings = settings_from_args(args, base)
    check_memory(camera.width * camera.height, scene.n_triangles, f"{camera.width}x{camera.height}")
    return scene, camera, settings


def _available_memory() -> int | None:
    """Bytes the process can still allocate: Linux's MemAvailable (free plus reclaimable page cache),
    else the free physical pages (which ignore the cache and would refuse renders that fit)."""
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


def check_memory(pixels: int, triangles: int, what: str, extra_bytes: int = 0) -> None:
    need = pixels * BYTES_PER_PIXEL + triangles * 200 + extra_bytes
    avail = _available_memory()
    if avail is None:  # pragma: no cover
        return
    if need > 0.8 * avail:
        raise InputError(f"image size {what} with {triangles} triangles needs about {need / 2**30:.1f} GiB, "
                         f"more than 80% of the {avail / 2**30:.1f} GiB available; use a smaller --width/--height")


def _init_capturing_stderr(wp) -> str:
    """``wp.init()`` with file descriptor 2 redirected to a temporary file; returns what was written
    there (Warp's native "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" line, which
    would otherwise break the one-line-error contract on machines without CUDA)."""
    import tempfile

    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # pragma: no cover - no usable fd 2
        wp.init()
        return ""
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        return tmp.read().decode(errors="replace")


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
    if threads is not None and threads < 1:
        raise InputError(f"--threads: expected >= 1, got {threads}")
    import warp as wp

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

