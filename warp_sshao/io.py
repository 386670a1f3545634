"""Output files (docs/conventions.md, "Output files"): multi-channel float32 EXR, tone-mapped sRGB PNG.

Every writer goes through ``atomic_output``: the data goes to a temporary file beside the target
and is renamed into place, so a failed or interrupted run leaves no partial file.
"""
from __future__ import annotations

import contextlib
import json
import os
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


def check_output_path(path: str | Path, formats=IMAGE_FORMATS) -> Path:
    """Validate an output path up front: known format, existing writable directory."""
    p = Path(path)
    if p.suffix.lower() not in formats:
        raise InputError(f"output '{p}': cannot write '{p.suffix or '(no extension)'}' files; "
                         f"expected one of {', '.join(formats)}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"output '{p}': directory '{parent}' does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"output '{p}': no permission to write in '{parent}'")
    if p.is_dir():
        raise InputError(f"output '{p}' is a directory; expected a file name")
    return p


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[str]:
    """Yield a temporary path beside `path`; rename it to `path` only if the block succeeds."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=p.suffix + ".tmp", dir=p.parent if str(p.parent) else ".")
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; an output gets the usual permissions
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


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
