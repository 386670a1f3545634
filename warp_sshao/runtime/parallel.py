"""Tiling over a thread pool.

Warp's CPU backend runs one launch on one thread but releases the GIL while it runs, so launching
independent tiles from a pool uses every core. On CUDA one launch already fills
the device, so there is a single tile.
"""
from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import warp as wp

from ..errors import InputError
from ..settings import threads_from_env

_CPU_FLAGS = getattr(wp.config, "cpu_compiler_flags", None) or "-march=native"  # Warp's own default


def _numpy_cpu_features() -> dict:
    """NumPy's run-time CPU feature table (CPUID and the OS's register-state check on x86, HWCAP on
    Arm), or {} where this NumPy has none."""
    for name in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:
            import importlib
            return dict(importlib.import_module(name).__cpu_features__)
        except (ImportError, AttributeError):
            continue
    return {}


def _cpuinfo_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def detect_isa() -> str:
    """The widest vector ISA of this CPU, the one Warp's CPU compiler targets (-march=native):
    "avx512" (AVX-512F: 16 float32 per register), "avx2" (with FMA: 8), "sse" (x86-64's baseline: 4),
    "neon" (aarch64: 4) or "generic"."""
    import platform

    machine = platform.machine().lower()
    if machine in ("aarch64", "arm64"):
        return "neon"
    if machine not in ("x86_64", "amd64", "i686", "x86"):
        return "generic"
    feats = _numpy_cpu_features()
    if feats:
        has = lambda name: bool(feats.get(name.upper()))  # noqa: E731
    else:
        flags = _cpuinfo_flags()
        has = lambda name: name.lower() in flags  # noqa: E731
    if has("avx512f"):
        return "avx512"
    if has("avx2") and (has("fma3") if feats else has("fma")):
        return "avx2"
    return "sse"


HOST_ISA = detect_isa()
# float32 per vector register of each ISA
VECTOR_FLOATS = {"avx512": 16, "avx2": 8, "sse": 4, "neon": 4, "generic": 4}

# Module options of the kernels with sample loops, which run across pixel lanes (``pixel_lanes``).
# clang uses 512-bit registers only when asked (-mprefer-vector-width=512; figure1 1280x720, 16
# samples, AVX-512: SSAO kernel 17.5 -> 13.4 ms, SSSHO 23.8 -> 16.8 ms against 256-bit registers);
# on other CPUs the flag names the register width they have. -ffp-contract=fast fuses Warp's
# one-operation-per-statement multiplies and adds into FMAs; interleave 1 keeps one vector body (SSAO
# kernel 15.1 -> 14.0 ms). -mstackrealign -mstack-alignment=64 puts the lane matrices kept on the
# stack at a fixed cache-line offset: without it a kernel's speed followed the caller's stack depth (a
# one-line change in run_tiles moved the SSAO kernel 18 -> 16 ms, SSSHO not at all). CUDA ignores these.
# max_unroll 64: every fixed-size loop inside a lane loop unrolls (Warp keeps loops over 16 as loops,
# which made the slice walk's 20-moment rotation scalar: bitmask kernel 640x360, one thread, AVX2,
# 40.8 -> 34.5 ms; SSAO unchanged).
_WIDTH_FLAG = (f" -mprefer-vector-width={VECTOR_FLOATS[HOST_ISA] * 32}"
               if HOST_ISA in ("avx512", "avx2", "sse") else "")
SIMD_OPTIONS = {
    "enable_backward": False,
    "max_unroll": 64,
    "cpu_compiler_flags": (f"{_CPU_FLAGS} -ffp-contract=fast -mllvm -force-vector-interleave=1"
                           f"{_WIDTH_FLAG} -mstackrealign -mstack-alignment=64"),
}


def interleaved_options(lanes: int) -> dict:
    """SIMD_OPTIONS for the slice walks (horizon.py), whose step loop holds both sides of a step (long
    chains: plane fetch, square root, arctangents): two vector bodies interleaved where `lanes` fill
    two registers (AVX2's 16 lanes), which overlaps more of the chains. 640x360, one thread, AVX2:
    bitmask kernel 30.6 -> 27.5 ms, horizon 23.2 -> 19.0, gtao 14.6 -> 12.9; SSAO's is faster with
    one (above). Where `lanes` fill one register (AVX-512's 16) two leave the loop scalar (8 lanes on
    AVX2: bitmask kernel 8x slower)."""
    if lanes < 2 * VECTOR_FLOATS[HOST_ISA]:
        return SIMD_OPTIONS
    flags = SIMD_OPTIONS["cpu_compiler_flags"].replace("-force-vector-interleave=1", "-force-vector-interleave=2")
    return {**SIMD_OPTIONS, "cpu_compiler_flags": flags}


# Arithmetic-bound per-pixel kernels without a sample loop: FMAs only (the blur: ~5%).
FMA_OPTIONS = {"enable_backward": False, "cpu_compiler_flags": f"{_CPU_FLAGS} -ffp-contract=fast"}

wp.set_module_options({"enable_backward": False})

_POOL: ThreadPoolExecutor | None = None
_THREADS: int | None = None


def quiet_warp() -> None:
    """Silence Warp's banner and per-module load lines (config.log_level in Warp >= 1.19,
    config.quiet before); warnings and errors still print."""
    if hasattr(wp.config, "log_level") and hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = True


def cpu_threads() -> int:
    """Worker count: set_threads, else WARP_SSHAO_THREADS if set, else the cores this process may use."""
    if _THREADS is not None:
        return _THREADS
    env = threads_from_env()
    if env is not None:
        return env
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def set_threads(n: int | None) -> None:
    """Override the worker count (None: back to the default). Used by the benchmark."""
    global _THREADS, _POOL
    _THREADS = None if n is None else max(1, int(n))
    if _POOL is not None:
        _POOL.shutdown(wait=True)
        _POOL = None


def tile_count(device) -> int:
    return cpu_threads() if wp.get_device(device).is_cpu else 1


def split(n: int, parts: int) -> list[tuple[int, int]]:
    """Split range(n) into at most `parts` contiguous, non-empty [begin, end) pieces."""
    parts = max(1, min(parts, n))
    bounds = [n * k // parts for k in range(parts + 1)]
    return [(bounds[k], bounds[k + 1]) for k in range(parts) if bounds[k + 1] > bounds[k]]


def run_tiles(fn: Callable[[int, int, int], None], n: int, device, per_thread: int = 1,
              max_tiles: int | None = None) -> None:
    """Call fn(tile_index, begin, end) for each tile of range(n), concurrently on CPU.
    `per_thread` > 1 cuts more tiles than workers so that uneven tiles (sky rows next to dense
    geometry) balance over the pool (``guided_split``); tile_index then exceeds the worker count.
    `max_tiles` caps the count for small work (one tile runs in the calling thread, with no
    hand-off). The workers pull the tiles (``run_items``): one hand-off to the pool per worker, not
    per tile (a hand-off costs ~60 us here, a launch ~15 us)."""
    workers = tile_count(device)
    parts = workers * (per_thread if wp.get_device(device).is_cpu else 1)
    if max_tiles is not None and max_tiles < parts:
        # the tile budget: a whole number per worker where there are enough for each
        parts = max(1, max_tiles - max_tiles % workers if max_tiles >= workers else max_tiles)
    if parts <= workers:
        tiles = split(n, parts)
    else:
        smallest = -(-n // (4 * parts))
        if max_tiles is not None:
            smallest = max(smallest, -(-n // max_tiles))
        tiles = guided_split(n, workers, smallest)
    if len(tiles) <= 1:
        for k, (b, e) in enumerate(tiles):
            fn(k, b, e)
        return
    run_items(lambda item: fn(item[0], *item[1]), list(enumerate(tiles)))


def guided_split(n: int, workers: int, smallest: int) -> list[tuple[int, int]]:
    """Split range(n) into contiguous tiles of decreasing size (guided self-scheduling): each takes
    1/(2 workers) of what is left, but at least `smallest` (a remainder under half of that joins the
    tile before it). Pulled in order, the large tiles keep the launches few and the small last ones
    let the workers finish together. Figure1 1280x720 SSSHO frames on two workers, idle worker time
    per frame over all stages and the part of it spent waiting for the other worker's last tile,
    medians of 30 frames, two runs: 16 equal row tiles 7.4 / 3.3 and 7.8 / 4.4 ms; these tiles (13,
    from 180 rows down to 12) 5.2 / 1.9 and 5.5 / 2.2 ms. At most ceil(n / smallest) tiles."""
    tiles: list[tuple[int, int]] = []
    b = 0
    while b < n:
        e = min(n, b + max(smallest, -(-(n - b) // (2 * workers))))
        if tiles and e - b < smallest / 2:
            tiles[-1] = (tiles[-1][0], e)
        else:
            tiles.append((b, e))
        b = e
    return tiles


def run_items(fn: Callable[[object], None], items: list) -> None:
    """Call fn(item) for each item on the pool's workers, each worker pulling the next item until none
    is left. The calling thread only waits, so Ctrl-C reaches it at once; an exception anywhere stops
    the workers after their current item and reaches the caller."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=cpu_threads(), thread_name_prefix="warp_sshao")
    todo = iter(items)
    lock = threading.Lock()
    stop = threading.Event()
    missing = object()

    def drain() -> None:
        while not stop.is_set():
            with lock:
                item = next(todo, missing)
            if item is missing:
                return
            try:
                fn(item)
            except BaseException:
                stop.set()
                raise

    futures = [_POOL.submit(drain) for _ in range(min(cpu_threads(), len(items)))]
    try:
        for f in futures:
            f.result()
    except BaseException:
        stop.set()
        raise


# Row tiles per worker for per-pixel kernels, as equal tiles: the shrinking tiles (``guided_split``)
# go down to a quarter of one. Enough to balance uneven rows, few enough that the per-launch cost
# (~20 us) stays negligible.
ROW_TILES_PER_THREAD = 8
# Pixels a row tile carries at least, so that on small images its launch (~15 us of Python holding the
# GIL) and the hand-off stay small against its run; an image under this size runs as one launch.
MIN_TILE_PIXELS = 1 << 14

_LOADED: set[tuple[str, str]] = set()
_ON_COMPILE: list = []  # at most one callback, called before the first compilation of the process
_LOAD_LOCK = threading.Lock()


def on_first_compile(callback: Callable[[], None] | None) -> None:
    """Call `callback()` once, just before ``ensure_loaded`` first compiles a module that the kernel
    cache does not hold (e.g. to tell the user why the first run waits); None removes it."""
    _ON_COMPILE[:] = [] if callback is None else [callback]


def is_compiled(module_name: str, device) -> bool:
    """Whether the kernel cache already holds module `module_name`'s binary for `device` (or the
    process has it loaded), so that loading it compiles nothing. Reads where Warp would write it; if
    this Warp version names its cache files otherwise, answers True (nothing is announced)."""
    dev = wp.get_device(device)
    module = wp.get_module(module_name)
    if (module_name, str(dev)) in _LOADED or not module.kernels:
        return True
    try:  # the names Module.load compiles to (Warp 1.20), for the block size wp.load_module picks
        from warp._src.context import _resolve_launch_block_dim

        block_dim = _resolve_launch_block_dim(dev, None if dev.is_cpu else module.options["block_dim"])
        folder = os.path.join(wp.config.kernel_cache_dir, module.get_module_identifier(block_dim))
        return os.path.exists(os.path.join(folder, module._get_compile_output_name(dev, block_dim=block_dim)))
    except Exception:  # pragma: no cover - a Warp that names its cache files otherwise
        return True


def ensure_loaded(module_name: str, device) -> None:
    """Compile/load a Warp module once before its kernels are launched from several threads."""
    dev = wp.get_device(device)
    key = (module_name, str(dev))
    if key in _LOADED:
        return
    with _LOAD_LOCK:
        if key in _LOADED:
            return
        if _ON_COMPILE and not is_compiled(module_name, dev):
            _ON_COMPILE.pop()()
        wp.load_module(module_name, device=dev)
        _LOADED.add(key)


# Pixels per kernel thread of the lane kernels on CPU ("pixel lanes", occlusion.common) for each
# vector ISA. AVX-512: one register of float32 (figure1 1280x720, 16 samples, against SIMD across 8
# samples of one pixel: SSAO kernel 31 -> 13.4 ms, SSSHO 48 -> 16.8 ms; 32 lanes: 15.2 and 24.7 ms).
# AVX2: two registers, the per-sample work (pattern loads, loop control) shared by twice the pixels
# (one thread, interleaved A/B: 8 lanes take 1.07x the time of 16 for SSAO's kernel, 1.05x for
# SSSHO's; docs/performance.md). SSE and NEON: two
# 128-bit registers likewise (not measured). Kernels whose per-lane sums outnumber the registers run
# them in blocks of one register (``register_block``).
ISA_LANES = {"avx512": 16, "avx2": 16, "sse": 8, "neon": 8, "generic": 4}
MAX_LANES = 64
# The lane count in use on CPU (None: the host's, ``cpu_lanes``); tests set it to build other widths.
CPU_LANES: int | None = None


def cpu_lanes() -> int:
    """Pixel lanes of the CPU kernels: WARP_SSHAO_LANES if set (1..MAX_LANES), else the host ISA's
    (``ISA_LANES[HOST_ISA]``). Raises InputError for a bad WARP_SSHAO_LANES."""
    if CPU_LANES is not None:
        return CPU_LANES
    env = os.environ.get("WARP_SSHAO_LANES", "").strip()
    if not env:
        return ISA_LANES[HOST_ISA]
    try:
        n = int(env)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_LANES:
        raise InputError(f"WARP_SSHAO_LANES: expected an integer 1..{MAX_LANES} (pixels per CPU kernel thread), "
                         f"got {env!r}")
    return n


def pixel_lanes(device) -> int:
    """Pixels per kernel thread of the lane kernels on `device`: ``cpu_lanes()`` on CPU, 1 on CUDA."""
    return cpu_lanes() if wp.get_device(device).is_cpu else 1


def device_isa(device) -> str:
    """What the lane kernels on `device` are built for: the CPU's ``HOST_ISA``, or "cuda sm_XY"."""
    dev = wp.get_device(device)
    return HOST_ISA if dev.is_cpu else f"cuda sm_{dev.arch}"


def register_block(lanes: int) -> int:
    """Lanes per vector register of the host (``VECTOR_FLOATS``), or the largest power of two under it
    that divides `lanes`: kernels whose per-lane sums outnumber the registers run their lanes in
    blocks of this width."""
    b = VECTOR_FLOATS[HOST_ISA]
    while lanes % b:
        b //= 2
    return b


def lane_module(name: str, lanes: int, options: dict) -> str:
    """The Warp module of module `name`'s kernels built for `lanes` pixel lanes, with `options`: one
    module per lane count, so that a device compiles only the variant it runs."""
    module = f"{name}.lanes{lanes}"
    wp.set_module_options(options, module=module)
    return module


def launch_rows(kernel, shape: tuple[int, int], inputs: list, device, lanes: int = 1,
                column_major: bool = False) -> None:
    """Launch a 2D per-pixel kernel whose first argument is `row0`, one tile of rows per worker.
    Kernels index their full-size outputs with ``row0 + row`` (``row, col = wp.tid()``); with `lanes`
    > 1 each thread shades `lanes` consecutive pixels from column ``col * lanes``. `column_major`: the
    kernel reads ``col, row = wp.tid()``, so that a worker runs down each column of its tile in turn."""
    height, width = shape
    ensure_loaded(kernel.module.name, device)

    def work(_k: int, r0: int, r1: int) -> None:
        dim = (r1 - r0, -(-width // lanes))
        wp.launch(kernel, dim=dim[::-1] if column_major else dim, inputs=[r0, *inputs], device=device)

    run_tiles(work, height, device, per_thread=ROW_TILES_PER_THREAD, max_tiles=height * width // MIN_TILE_PIXELS)


def launch_items(kernel, items: wp.array, inputs: list, device, pixels_per_item: int = 1) -> None:
    """Launch a kernel over a list of work items (an int32 array its threads read, e.g.
    ``nonzero_items``), one thread each, in tiles over the workers as ``launch_rows`` does. Its first
    two arguments are `item0` and `items`: thread (i, 0) takes items[item0 + i]. `pixels_per_item`
    sizes the tiles (``MIN_TILE_PIXELS``)."""
    n = items.shape[0]
    if n == 0:
        return
    ensure_loaded(kernel.module.name, device)

    def work(_k: int, b: int, e: int) -> None:
        wp.launch(kernel, dim=(e - b, 1), inputs=[b, items, *inputs], device=device)

    run_tiles(work, n, device, per_thread=ROW_TILES_PER_THREAD, max_tiles=n * pixels_per_item // MIN_TILE_PIXELS)


def nonzero_items(groups: wp.array, spread: tuple[int, int] = (0, 0)) -> wp.array:
    """The flat indices (row * groups per row + group) of the nonzero entries of `groups` (H, G),
    each first spread to its neighbours within `spread` = (rows, groups) either side, as int32."""
    m = groups.numpy() != 0
    for axis, k in enumerate(spread):
        for _ in range(k):  # one step either side per round
            grown = m.copy()
            if axis == 0:
                grown[1:] |= m[:-1]
                grown[:-1] |= m[1:]
            else:
                grown[:, 1:] |= m[:, :-1]
                grown[:, :-1] |= m[:, 1:]
            m = grown
    return wp.array(np.flatnonzero(m).astype(np.int32), dtype=wp.int32, device=groups.device)


@functools.cache
def _all_items(shape: tuple[int, int], device: str) -> wp.array:
    return wp.array(np.arange(shape[0] * shape[1], dtype=np.int32), dtype=wp.int32, device=device)


def all_items(shape: tuple[int, int], device) -> wp.array:
    """Every flat index of an (H, G) array of groups, ``nonzero_items``' layout."""
    return _all_items(tuple(shape), str(wp.get_device(device)))
