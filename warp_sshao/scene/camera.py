"""Look-at pinhole camera (docs/conventions.md, "Coordinates and pixels").

Camera space is right-handed, +X right, +Y up, looking down -Z. Pixel (i, j) is column i, row j
(row 0 at the top); its centre ray is (x * tan(fov/2) * aspect, y * tan(fov/2), -1) with
x = 2(i + 0.5)/width - 1 and y = 1 - 2(j + 0.5)/height. Depth is -z.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import require_file
from ..settings import MAX_SIDE
from .meshio import MAX_COORD

MAX_CAMERA_COORD = 10 * MAX_COORD  # eye/target (see meshio.MAX_COORD): distances^2 stay inside float32
MIN_FRAMED_SIZE = 1e-9  # smallest scene (bounding-box diagonal) frame_bounds frames

CAMERA_KEYS = ("eye", "target", "up", "fov_y_deg", "width", "height", "near", "far")
REQUIRED_KEYS = ("eye", "target", "up", "fov_y_deg", "width", "height")
# A pixel must span at least this angle: float32 positions carry ~1e-7 of their distance, so narrower
# pixels all see the same point (fov_y_deg = 1e-8 rendered nothing).
MIN_PIXEL_RADIANS = 1e-6
MAX_CAMERA_FILE_BYTES = 1 << 20


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y_deg: float = 45.0
    width: int = 320
    height: int = 240
    near: float = 0.01
    far: float = 1000.0

    def __post_init__(self):
        validate_camera(self, "camera")

    # --- derived -------------------------------------------------------------------------
    @property
    def aspect(self) -> float:
        return self.width / self.height

    @property
    def tan_half_fov(self) -> float:
        return math.tan(math.radians(self.fov_y_deg) * 0.5)

    def _pose(self) -> tuple[tuple, tuple, tuple]:
        """(eye, target, up) as float tuples, the key of the cached pose helpers."""
        return tuple(map(float, self.eye)), tuple(map(float, self.target)), tuple(map(float, self.up))

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space (right r, true up u, forward f); camera -Z is f. Read-only arrays, computed once
        per (eye, target, up): a frame asks for them several times (~40 us each)."""
        return _basis(*self._pose())

    def view_rotation(self) -> np.ndarray:
        """3x3 rotation taking world directions to camera space (rows r, u, -f), read-only."""
        return _view_rotation(*self._pose())

    def view_matrix(self) -> np.ndarray:
        """4x4 world-to-camera matrix (float64), read-only."""
        return _view_matrix(*self._pose())

    def pixel_rays(self) -> np.ndarray:
        """(height, width, 3) camera-space ray directions through pixel centres (z = -1)."""
        i = np.arange(self.width) + 0.5
        j = np.arange(self.height) + 0.5
        x = 2.0 * i / self.width - 1.0
        y = 1.0 - 2.0 * j / self.height
        xx, yy = np.meshgrid(x * self.tan_half_fov * self.aspect, y * self.tan_half_fov)
        return np.stack([xx, yy, -np.ones_like(xx)], axis=-1)

    def with_size(self, width: int | None = None, height: int | None = None) -> "Camera":
        return Camera(**{**asdict(self), "width": int(width or self.width), "height": int(height or self.height)})

    def to_json_dict(self) -> dict:
        d = asdict(self)
        d["eye"], d["target"], d["up"] = list(self.eye), list(self.target), list(self.up)
        return d


def _vec3(value, name: str, source: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise InputError(f"{source}: '{name}' must be a list of 3 numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise InputError(f"{source}: '{name}' must be a list of 3 finite numbers, got {value!r}")
    if max(abs(x) for x in v) > MAX_CAMERA_COORD:
        raise InputError(f"{source}: '{name}' coordinates must lie within +-{MAX_CAMERA_COORD:g}, got {list(v)}")
    return v


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@functools.lru_cache(maxsize=256)
def _basis(eye: tuple, target: tuple, up: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = np.asarray(eye, np.float64)
    f = np.asarray(target, np.float64) - e
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, np.float64))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return _read_only(r), _read_only(u), _read_only(f)


@functools.lru_cache(maxsize=256)
def _view_rotation(eye: tuple, target: tuple, up: tuple) -> np.ndarray:
    r, u, f = _basis(eye, target, up)
    return _read_only(np.stack([r, u, -f]))


@functools.lru_cache(maxsize=256)
def _view_matrix(eye: tuple, target: tuple, up: tuple) -> np.ndarray:
    rot = _view_rotation(eye, target, up)
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ np.asarray(eye, np.float64)
    return _read_only(m)


def validate_camera(cam: Camera, source: str) -> None:
    """Raise InputError (naming `source`) unless the camera is usable."""
    for key in ("eye", "target", "up"):
        object.__setattr__(cam, key, _vec3(getattr(cam, key), key, source))
    for key in ("width", "height"):
        v = getattr(cam, key)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) and not (isinstance(v, float) and v.is_integer()):
            raise InputError(f"{source}: '{key}' must be a whole number of pixels, got {v!r}")
        v = int(v)
        if not 1 <= v <= MAX_SIDE:
            raise InputError(f"{source}: '{key}' must be between 1 and {MAX_SIDE} pixels, got {v}")
        object.__setattr__(cam, key, v)
    for key in ("fov_y_deg", "near", "far"):
        v = getattr(cam, key)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
            raise InputError(f"{source}: '{key}' must be a finite number, got {v!r}")
        object.__setattr__(cam, key, float(v))
    if not 0.0 < cam.fov_y_deg < 180.0:
        raise InputError(f"{source}: 'fov_y_deg' must be in (0, 180) degrees, got {cam.fov_y_deg}")
    if math.radians(cam.fov_y_deg) / cam.height < MIN_PIXEL_RADIANS:
        lowest = math.degrees(MIN_PIXEL_RADIANS * cam.height)
        raise InputError(f"{source}: 'fov_y_deg' {cam.fov_y_deg:g} over {cam.height} pixels is below float32 "
                         f"precision ({MIN_PIXEL_RADIANS:g} rad per pixel); expected at least {lowest:.3g} degrees")
    if not 0.0 < cam.near < cam.far:
        raise InputError(f"{source}: need 0 < near < far, got near={cam.near}, far={cam.far}")
    f = np.subtract(cam.target, cam.eye)
    if np.linalg.norm(f) < 1e-12:
        raise InputError(f"{source}: 'eye' equals 'target'; the camera has no view direction")
    up = np.asarray(cam.up, float)
    if np.linalg.norm(up) < 1e-12 or np.linalg.norm(np.cross(f / np.linalg.norm(f), up / np.linalg.norm(up))) < 1e-6:
        raise InputError(f"{source}: 'up' {list(cam.up)} is zero or parallel to the view direction")


def camera_from_dict(d: dict, source: str) -> Camera:
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object with keys {', '.join(REQUIRED_KEYS)}")
    unknown = sorted(set(d) - set(CAMERA_KEYS))
    if unknown:
        raise InputError(f"{source}: unknown camera key '{unknown[0]}' (expected {', '.join(CAMERA_KEYS)})")
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise InputError(f"{source}: missing camera key '{missing[0]}'")
    try:
        return Camera(**{k: d[k] for k in CAMERA_KEYS if k in d})
    except InputError as e:  # Camera's own validation names only "camera": name the source instead
        raise InputError(f"{source}: {str(e).removeprefix('camera: ')}") from None


def load_camera(path: str | Path) -> Camera:
    """Read a camera JSON file (docs/conventions.md) with the same strictness as scene files."""
    p = require_file(path, f"camera file '{path}'")
    if p.stat().st_size > MAX_CAMERA_FILE_BYTES:
        raise InputError(f"camera file '{p}': {p.stat().st_size} bytes; expected a camera JSON object "
                         f"(at most {MAX_CAMERA_FILE_BYTES >> 10} kB)")
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"camera file '{p}': not valid JSON ({e.__class__.__name__}: {e})") from None
    except RecursionError:
        raise InputError(f"camera file '{p}': not valid JSON (arrays or objects nested too deeply)") from None
    except ValueError as e:  # an integer of more digits than Python converts
        raise InputError(f"camera file '{p}': not valid JSON ({str(e)[:200]})") from None
    try:
        return camera_from_dict(d, f"camera file '{p}'")
    except TypeError as e:  # pragma: no cover - dataclass arg errors
        raise InputError(f"camera file '{p}': {e}") from None


FRAME_FILL = 0.9  # the framed bounding box spans this fraction of the image's width or height


FRAMED_POINTS = 20000  # at most this many of `points` are projected (an even subsample)


def frame_bounds(lo, hi, width: int = 320, height: int = 240, fov_y_deg: float = 40.0, points=None) -> Camera:
    """Default camera for a bare mesh: looks at the bounds' centre from the front-above (+Z, +Y), +Y up,
    from the nearest distance at which all of `points` (the mesh's vertices; default the eight corners
    of the bounding box) lie inside FRAME_FILL of the image, so that the object fills the frame along
    its tighter side."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = 0.5 * (lo + hi)
    diag = float(np.linalg.norm(hi - lo))
    if 0.0 < diag < MIN_FRAMED_SIZE:  # the float32 kernels underflow (cross products ~ length^4)
        raise InputError(f"the geometry is too small to frame a camera on (bounding-box diagonal {diag:.3g}; "
                         f"expected at least {MIN_FRAMED_SIZE:g}): scale it up")
    radius = 0.5 * diag
    if not radius > 0.0:  # a single point: some small size relative to where it is
        radius = 1e-3 * max(1.0, float(np.abs(c).max()))
        lo, hi, points = c - radius, c + radius, None
    view = np.array([0.0, 0.45, 1.0])
    view /= np.linalg.norm(view)
    f = -view
    r = np.cross(f, (0.0, 1.0, 0.0))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    if points is None:
        points = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    points = np.asarray(points, np.float64).reshape(-1, 3)
    corners = points[:: -(-len(points) // FRAMED_POINTS)] - c
    tan_y = math.tan(math.radians(fov_y_deg) * 0.5) * FRAME_FILL
    tan_x = tan_y * width / height
    # corner k at depth dist + corners[k].f must satisfy |x| <= tan_x depth and |y| <= tan_y depth
    depth_off = corners @ f
    need = np.maximum(np.abs(corners @ r) / tan_x, np.abs(corners @ u) / tan_y) - depth_off
    dist = max(float(need.max()), float((-depth_off).max()) + 0.05 * radius)
    eye = c + view * dist
    return Camera(eye=tuple(eye), target=tuple(c), up=(0.0, 1.0, 0.0), fov_y_deg=fov_y_deg,
                  width=width, height=height, near=max(dist - radius * 1.5, dist * 1e-3) * 0.5,
                  far=(dist + radius) * 4.0)


def orbit_camera(camera: Camera, angle: float) -> Camera:
    """`camera` rotated by `angle` radians about the axis through its target along its up vector."""
    up = np.asarray(camera.up, float)
    up /= np.linalg.norm(up)
    target = np.asarray(camera.target, float)
    v = np.asarray(camera.eye, float) - target
    c, s = math.cos(angle), math.sin(angle)
    v_rot = v * c + np.cross(up, v) * s + up * np.dot(up, v) * (1 - c)  # Rodrigues
    return Camera(eye=tuple(target + v_rot), target=camera.target, up=camera.up, fov_y_deg=camera.fov_y_deg,
                  width=camera.width, height=camera.height, near=camera.near, far=camera.far)


def ring_views(camera: Camera, centre, n: int) -> list[Camera]:
    """`n` views of a ring about the vertical axis (the camera's up) through `centre`: view k is
    `camera` turned by 360 k / n degrees, eye and target together, so every view keeps the camera's
    distance and elevation from `centre` (view 0 is `camera` itself)."""
    up = np.asarray(camera.up, float)
    up /= np.linalg.norm(up)
    c = np.asarray(centre, float)
    views = []
    for k in range(n):
        a = 2.0 * math.pi * k / n
        cos, sin = math.cos(a), math.sin(a)

        def turn(p):
            v = np.asarray(p, float) - c
            return tuple(c + v * cos + np.cross(up, v) * sin + up * np.dot(up, v) * (1 - cos))  # Rodrigues

        views.append(camera if k == 0 else Camera(eye=turn(camera.eye), target=turn(camera.target), up=camera.up,
                                                   fov_y_deg=camera.fov_y_deg, width=camera.width,
                                                   height=camera.height, near=camera.near, far=camera.far))
    return views
