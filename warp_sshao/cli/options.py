"""What the commands share: scene and settings arguments, loading and validating the inputs before
any work, the memory guard and Warp's start-up."""
from __future__ import annotations

import argparse
import os
import sys

from ..errors import InputError
from ..settings import METHODS, Settings

DEFAULT_SCENE = "figure1"
# Per pixel the render keeps ~40 float32 buffers (G-buffer, SH vectors before and after filtering),
# and the buffer pool (buffers.py) keeps released ones for the next frame; measured peak ~580 B/px
# (sshao, 4 bands, EXR output, 1024x1024: 808 MB resident against 203 MB at 64x64), plus a margin.
BYTES_PER_PIXEL = 750
BYTES_PER_GIF_PIXEL = 4  # --orbit keeps every frame: RGB uint8 + its palette image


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
    p.add_argument("--width", type=int, help="image width in pixels, 1..16384 (default: the camera's, 320)")
    p.add_argument("--height", type=int, help="image height in pixels, 1..16384 (default: the camera's, 240)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: CUDA where present, else CPU)")
    p.add_argument("--threads", type=int, default=None, help="CPU worker threads (default: all cores)")


def add_settings_args(p: argparse.ArgumentParser, method_default: str | None = "sshao") -> None:
    d = Settings()
    if method_default is not None:
        p.add_argument("--method", choices=METHODS, default=None,
                       help=f"gbuffer | ssao | sshao (the paper) | ssdo | gt (ray-traced SH truth) | reference "
                            f"(ray-traced, not band-limited) (default: the scene's, else {method_default})")
    p.add_argument("--samples", type=int, help=f"screen-space samples per pixel N, 1..4096 (default {d.samples}); cost ~N")
    p.add_argument("--bands", type=int, help=f"SH bands L, 1..4 (default {d.bands}); 1 = plain AO")
    p.add_argument("--radius", type=float_or_inf,
                   help="occlusion radius R in world units, > 0 or inf (default: the scene's, else 10%% of its "
                        "bounding-box diagonal)")
    p.add_argument("--seed", type=int, help=f"pattern and ray seed, >= 0 (default {d.seed})")
    p.add_argument("--distances", choices=("volume", "sphere"),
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


def settings_from_args(args, base: Settings) -> Settings:
    changes = {}
    for name in ("method", "samples", "bands", "radius", "seed", "distances", "range_check", "interleave", "deinterleave",
                 "lowpass_sigma_deg", "gt_rays"):
        v = getattr(args, name, None)
        if v is not None:
            changes[name] = v
    return base.with_(**changes)


def load_inputs(args):
    """Scene, camera and settings from the command line, all validated before any work starts."""
    from ..scene.camera import load_camera
    from ..scene.files import load_scene
    from ..settings import settings_from_dict

    for key in ("width", "height"):
        v = getattr(args, key, None)
        if v is not None and not 1 <= v <= 16384:
            raise InputError(f"--{key}: expected 1..16384 pixels, got {v}")
    scene = load_scene(args.scene)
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


def init_warp(device: str | None, threads: int | None):
    if threads is not None and threads < 1:
        raise InputError(f"--threads: expected >= 1, got {threads}")
    import warp as wp

    from ..runtime.parallel import cpu_lanes
    cpu_lanes()  # a bad WARP_SSHAO_LANES fails here, before any work
    captured = _init_capturing_stderr(wp)
    wants_cuda = device is not None and str(device).startswith("cuda")
    if threads is not None:
        from ..runtime.parallel import set_threads
        set_threads(threads)
    if device is None:  # CPU fallback is the expected case: Warp's "no CUDA driver" line is noise
        return wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    try:
        dev = wp.get_device(device)
    except Exception:
        avail = ", ".join(str(d) for d in wp.get_devices())
        why = " ".join(captured.split())
        raise InputError(f"--device: unknown Warp device '{device}' (available: {avail})"
                         + (f"; Warp said: {why}" if wants_cuda and why else "")) from None
    if wants_cuda and captured:  # CUDA was asked for: pass on what Warp had to say about it
        sys.stderr.write(captured)
    return dev

