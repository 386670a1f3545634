"""Output files (docs/conventions.md, "Output files"): multi-channel float32 EXR, tone-mapped sRGB PNG.

Every writer goes through ``atomic_output``: the data goes to a temporary file beside the target
and is renamed into place, so a failed or interrupted run leaves no partial file. ``check_output_path``
validates a target before any work, down to creating and removing a probe file in its folder.
``require_file`` does the same for an input file.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError

IMAGE_FORMATS = (".exr", ".png")
# The EXR channels (docs/conventions.md, "Output files"), in file order: each buffer and its channels.
# The SH buffers hold one channel per coefficient, "shV.0" .. "shV.<bands^2 - 1>" (``channel_names``).
EXR_CHANNELS = {
    "rgb": ("R", "G", "B"),                     # shaded linear radiance
    "coverage": ("A",),                         # 1 where geometry covers the pixel, else 0
    "depth": ("Z",),                            # camera-space depth -z, 0 on background
    "position": ("position.X", "position.Y", "position.Z"),        # camera space
    "sh_normal": ("sh_normal.X", "sh_normal.Y", "sh_normal.Z"),    # camera space
    "geo_normal": ("geo_normal.X", "geo_normal.Y", "geo_normal.Z"),  # camera space
    "albedo": ("albedo.R", "albedo.G", "albedo.B"),
    "prim_index": ("prim_index",),              # the file's triangle index, -1 on background
    "ao": ("ao",),
    "shV": ("shV.{k}",),
    "shT": ("shT.{k}",),
    "bent_normal": ("bent_normal.X", "bent_normal.Y", "bent_normal.Z"),  # camera space
    "direct": ("direct.R", "direct.G", "direct.B"),        # with indirect on: the direct light alone
    "indirect": ("indirect.R", "indirect.G", "indirect.B"),  # with indirect on: the one bounce alone
    "motion": ("motion.X", "motion.Y"),         # previous position minus this one, pixels (+x right, +y down)
}


def channel_names(buffer: str, coefficients: int = 0) -> tuple[str, ...]:
    """The EXR channel names of `buffer` (``EXR_CHANNELS``); an SH buffer has `coefficients` of them."""
    names = EXR_CHANNELS[buffer]
    if "{k}" in names[0]:
        return tuple(names[0].format(k=k) for k in range(coefficients))
    return names


def split_channels(buffer: str, a: np.ndarray, coefficients: int = 0) -> dict[str, np.ndarray]:
    """(H, W) or (H, W, C) array -> {channel name: (H, W) array} of `buffer`."""
    names = channel_names(buffer, coefficients)
    if a.ndim == 2:
        return {names[0]: a}
    return {name: a[..., k] for k, name in enumerate(names)}


# errno values that mean the user's disk, quota or file-size limit, not a failure of this program
DISK_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EFBIG", "EROFS") if hasattr(errno, n))
_DISK_TEXTS = ("No space left on device", "Disk quota exceeded", "File too large", "Read-only file system")
_live_temps: set[str] = set()  # temporary outputs being written, for remove_temp_files


def _stat(p: Path, what: str) -> os.stat_result | None:
    """os.stat, None when `p` does not exist; other failures as an InputError naming `what`."""
    try:
        return p.stat()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        why = {errno.ENAMETOOLONG: "the name is too long", errno.ELOOP: "a symbolic link loop",
               errno.EACCES: "permission denied"}.get(e.errno, e.strerror)
        raise InputError(f"{what}: cannot be looked up ({why})") from None


def require_file(path: str | Path, what: str) -> Path:
    """`path` as a readable regular file, else an InputError: "<what> does not exist / is a directory /
    is not a regular file / cannot be read"."""
    p = Path(path)
    st = _stat(p, what)
    if st is None:
        dangling = p.is_symlink()
        raise InputError(f"{what} {'is a symbolic link to a missing file' if dangling else 'does not exist'}")
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{what} is a directory; expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} is not a regular file (a device, FIFO or socket); expected a file")
    if not os.access(p, os.R_OK):
        raise InputError(f"{what} cannot be read (permission denied)")
    return p


def _temp_prefix(p: Path) -> str:
    # at most 64 bytes of the name: the temporary name must fit where the target's name just fits
    stem = p.stem.encode()[:64].decode(errors="ignore")
    return f".{stem}."


def _name_max(folder: Path) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def check_output_path(path: str | Path, formats=IMAGE_FORMATS, create_folder: bool = False) -> Path:
    """Validate an output path before any work: a known format, a name the file system takes, an
    existing folder (or, with `create_folder`, one that can be made in an existing folder) where a
    probe file can be created, and no directory or special file in the target's place."""
    p = Path(path)
    if p.suffix.lower() not in formats:
        raise InputError(f"output '{p}': cannot write '{p.suffix or '(no extension)'}' files; "
                         f"expected one of {', '.join(formats)}")
    parent = p.parent if str(p.parent) else Path(".")
    what = f"output '{p}'"
    pst = _stat(parent, what)
    if pst is None and create_folder:
        if parent.is_symlink():
            raise InputError(f"{what}: folder '{parent}' is a symbolic link to a missing directory")
        _probe(parent.parent if str(parent.parent) else Path("."), what, f"create the folder '{parent}' in")
        return p
    if pst is None:
        how = "is a symbolic link to a missing directory" if parent.is_symlink() else "does not exist"
        raise InputError(f"{what}: directory '{parent}' {how}")
    if not stat.S_ISDIR(pst.st_mode):
        raise InputError(f"{what}: '{parent}' is not a directory")
    if len(p.name.encode()) > _name_max(parent):
        raise InputError(f"{what}: the file name is {len(p.name.encode())} bytes; expected at most "
                         f"{_name_max(parent)}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{what}: no permission to write in '{parent}'")
    st = _stat(p, what)
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise InputError(f"output '{p}' is a directory; expected a file name")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} exists and is not a regular file (a device, FIFO or socket); expected a file name")
    _probe(parent, what, "write in", _temp_prefix(p), p.suffix + ".tmp")
    return p


def check_output_folder(path: str | Path, what: str) -> Path:
    """Validate an output folder that will be created with its parents: no file in its place or in
    a parent's, and a probe file can be made in the nearest folder that exists."""
    p = Path(path)
    probe = p
    while True:
        st = _stat(probe, f"{what} '{p}'")
        if st is not None:
            break
        if probe.is_symlink():
            raise InputError(f"{what} '{p}': '{probe}' is a symbolic link to a missing directory")
        if probe.parent == probe:
            break
        probe = probe.parent if str(probe.parent) else Path(".")
    if st is not None and not stat.S_ISDIR(st.st_mode):
        raise InputError(f"{what} '{p}': '{probe}' exists and is not a directory")
    _probe(probe, f"{what} '{p}'", "write in")
    return p


def _probe(folder: Path, what: str, doing: str, prefix: str = ".warp-sshao-probe.", suffix: str = ".tmp") -> None:
    """Create and remove a file in `folder` as a write will (/proc, /sys, read-only mounts and full
    disks pass the permission bits but fail here)."""
    if not folder.is_dir():
        raise InputError(f"{what}: directory '{folder}' does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
    except OSError as e:
        raise InputError(f"{what}: cannot {doing} '{folder}' ({e.strerror})") from None
    _live_temps.add(tmp)
    try:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    finally:
        _live_temps.discard(tmp)


def disk_error_text(e: BaseException) -> str | None:
    """The reason when `e` is the disk's (full, over quota, file size limit, read-only), else None.
    Writers in C++ (OpenEXR) report it as a RuntimeError carrying the system's message."""
    if isinstance(e, OSError) and e.errno in DISK_ERRNOS:
        return e.strerror or os.strerror(e.errno)
    text = str(e)
    return next((t for t in _DISK_TEXTS if t in text), None)


def remove_temp_files() -> None:
    """Remove the temporary outputs being written (the signal handler's clean-up)."""
    for tmp in list(_live_temps):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        _live_temps.discard(tmp)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[str]:
    """Yield a temporary path beside `path`; rename it to `path` only if the block succeeds."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(p), suffix=p.suffix + ".tmp", dir=p.parent if str(p.parent) else ".")
    _live_temps.add(tmp)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; an output gets the usual permissions
        os.replace(tmp, p)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        why = disk_error_text(e) if isinstance(e, Exception) else None
        if why:
            kept = " (the existing file is unchanged)" if p.exists() else ""
            raise InputError(f"output '{p}': {why} while writing; nothing was written{kept}") from None
        raise
    finally:
        _live_temps.discard(tmp)


def write_exr(path: str | Path, channels: dict[str, np.ndarray], header: dict | None = None) -> None:
    """Write float32 channels (each (height, width)) and header attributes: strings, ints, floats
    and float32 arrays of shape (3,) (V3f) or (4, 4) (M44f) as those EXR types; booleans as ints,
    anything else as a JSON string."""
    import OpenEXR

    chans = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in channels.items()}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for k, v in (header or {}).items():
        if isinstance(v, bool):
            v = int(v)
        typed = isinstance(v, (str, int, float)) or (isinstance(v, np.ndarray) and v.dtype == np.float32
                                                     and v.shape in ((3,), (4, 4)))
        hdr[k] = v if typed else json.dumps(v)
    with atomic_output(path) as tmp:
        with OpenEXR.File(hdr, chans) as f:
            f.write(tmp)


def read_exr(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read every channel (as float32 arrays) and the header of an EXR file."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        chans = {name: np.asarray(c.pixels, dtype=np.float32) for name, c in f.channels().items()}
        header = dict(f.header())
    return chans, header


TONE_KNEE = 0.5  # the tone curve is the identity up to here: mid-grey 0.5 shows as sRGB 188 of 255


def tonemap(rgb: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """Linear radiance -> display [0, 1], after scaling by 2^`exposure` (stops). The identity up to
    the knee k = TONE_KNEE (so 0.5 stays 0.5, and shading below it keeps its ratios), then an
    exponential shoulder k + (1 - k)(1 - exp(-(x - k)/(1 - k))) with slope 1 at the knee that rolls
    highlights off towards 1 instead of clipping them (x = 1 shows as 0.816, x = 2 as 0.975)."""
    k = np.float32(TONE_KNEE)
    x = np.maximum(np.asarray(rgb, np.float32) * np.float32(2.0 ** exposure), np.float32(0.0))
    shoulder = k + (1 - k) * -np.expm1(-(np.maximum(x, k) - k) / (1 - k))
    return np.where(x <= k, x, shoulder).astype(np.float32)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    out = x * np.float32(12.92)
    hi = x > 0.0031308
    out[hi] = np.float32(1.055) * np.power(x[hi], np.float32(1.0 / 2.4)) - np.float32(0.055)
    return out


def to_display(img: np.ndarray, tone: bool = True, exposure: float = 0.0) -> np.ndarray:
    """(H, W[, 3]) linear -> (H, W, 3) uint8 sRGB: radiance tone-mapped (``tonemap``), values in [0, 1]
    such as ao (`tone` False) only scaled by 2^`exposure` and clipped."""
    a = np.asarray(img, np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if tone:
        a = tonemap(a, exposure)
    elif exposure:
        a = a * np.float32(2.0 ** exposure)
    return (srgb_encode(a) * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)


def write_png(path: str | Path, rgb8: np.ndarray) -> None:
    from PIL import Image

    with atomic_output(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb8)).save(tmp, format="PNG")


def write_animation(path: str | Path, frames: list[np.ndarray], fps: float = 24.0) -> None:
    """Write uint8 frames as an animated GIF."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    with atomic_output(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(round(1000.0 / fps)), loop=0)


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """`img` (uint8 RGB) with `text` on a black box in its top-left corner."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    box = d.textbbox((4, 3), text)
    d.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
    d.text((4, 3), text, fill=(255, 255, 255))
    return np.asarray(im)


def save_figure(fig, path: str | Path, dpi: int = 110) -> None:
    """Write a matplotlib figure as PNG through ``atomic_output``, then close it."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
