"""Scenes: meshes with albedo and optional rigid animation, lighting, a camera and raw render settings.

``load_scene(spec)`` accepts a built-in scene name (``list_scenes()``), a ``.toml`` scene file or a
mesh file (see ``meshio.SUPPORTED_EXTENSIONS``). A bare mesh becomes a scene with albedo 0.8 grey,
``DEFAULT_LIGHTING`` (key + fill distant lights and a dim sky), turned so that its up axis (``up``,
default y) is +Y, standing on a ground plane (``ground``, default on: the contact shadows are what
the method is about) and framed by a ``camera.frame_bounds`` camera; its occlusion radius is 10% of
the mesh's own bounding-box diagonal, the ground not counted.

TOML scene files (strict: an unknown key anywhere, a wrong type or a missing referenced file is an
``InputError`` naming the file and the key path, e.g. ``mesh[2].albdo``; array indices count from 0)::

    name = "my scene"                 # optional (default: the file's stem)
    description = "one line"          # optional
    [camera]                          # docs/conventions.md camera keys: eye, target, up, fov_y_deg, width,
    eye = [0, 1, 3]                   #   height, near, far. up defaults to [0, 1, 0], width x height
    target = [0, 0.5, 0]              #   to 320 x 240. No [camera]: framed from the scene bounds.
    fov_y_deg = 45
    [render]                          # scalars passed through as Scene.settings (validated by
    samples = 16                      #   settings.settings_from_dict): any field of settings.Settings,
    distances = "sphere"              #   e.g. method, samples, bands, radius, seed, distances
    [[mesh]]                          # exactly one of `file` or `shape`
    file = "bunny.ply"                # relative to this file; "warp:PATH" is relative to the
    crease_deg = 30                   #   installed warp package. crease_deg (file only): recompute
                                      #   normals with this crease angle instead of the file's own.
    [[mesh]]
    shape = "box"                     # box: size (number or [3]), default 1
    size = [1, 0.5, 1]                # plane (XZ, facing +Y): size (number or [2]), subdivisions
    translate = [0, 0.25, 0]          # sphere: radius, segments (n_lat; n_lon = 2 segments)
    rotate_deg = [0, 30, 0]           # cylinder (axis Y, centred): radius, height, segments
    scale = 1.0                       # torus (in XZ, axis Y): radius, minor_radius, segments
    albedo = [0.8, 0.8, 0.8]          # linear RGB in [0, 1]
    [mesh.animation]                  # rotation: rotate_axis (default [0,1,0]), degrees_per_second,
    degrees_per_second = 45           #   pivot (default: the mesh's translate); or translation:
                                      #   velocity [3] in units per second
    [[light]]                         # distant light: direction (towards the light), color
    direction = [-1, 1, 0.5]          #   (irradiance on a facing surface, linear RGB in [0, 1e6],
    color = [1, 1, 1]                 #   default [1, 1, 1]), angular_radius_deg (0.01..90, default 5)
    [sky]
    color = [0.05, 0.05, 0.05]        # constant sky radiance, [0, 1e6]
    [environment]
    file = "studio.exr"               # lat-long EXR (lights.Environment), relative to this file
    scale = 1.0                       # [0, 1e6], and the scaled radiance at most 1e6

The mesh transform is: scale, then rotate_deg (XYZ Euler: about X, then Y, then Z; all about the
origin), then translate. Ranges: translate, pivot and velocity within +-1e8 (meshio.MAX_COORD),
rotate_deg and degrees_per_second within +-1e6; every mesh, placed, must lie within +-1e8 and span
at least 16 float32 steps where it lies (``meshio.check_resolvable``). A scene file without any of
[[light]], [sky], [environment] gets ``DEFAULT_LIGHTING``; otherwise exactly the lighting it lists.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import tomllib

from ..errors import InputError
from ..io import require_file
from ..settings import FIELD_NAMES
from . import meshio
from .camera import CAMERA_KEYS, Camera, camera_from_dict, frame_bounds
from .lights import MAX_RADIANCE, MIN_ANGULAR_RADIUS_DEG, DistantLight, Environment, Lighting


def _scenes_dir() -> Path:
    """The built-in scene files (package data, ``warp_sshao/scenes``)."""
    return Path(__file__).resolve().parent.parent / "scenes"


SCENES_DIR = _scenes_dir()
DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 240
DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
DEFAULT_LIGHTING = Lighting(
    lights=(DistantLight((0.5, 1.0, 0.7), (2.2, 2.1, 1.9), 5.0),     # key: warm, front-right above
            DistantLight((-0.8, 0.5, 0.3), (0.5, 0.55, 0.65), 10.0)),  # fill: cool, left
    sky=(0.06, 0.065, 0.075),
)
RENDER_KEYS = FIELD_NAMES  # [render] takes exactly the Settings fields
WARP_PREFIX = "warp:"
# rotations taking a mesh file's up axis to the scenes' +Y (right-handed, det +1)
UP_AXES = {
    "x": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),  # +90 deg about Z: x -> y
    "y": np.eye(3),
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # -90 deg about X: z -> y
}
GROUND_SIZE = 12.0  # side of a bare mesh's ground plane, in the mesh's bounding-box diagonals
GROUND_ALBEDO = (0.75, 0.75, 0.75)
MAX_DEGREES = 1e6  # rotate_deg and degrees_per_second: float64 sin/cos stay exact to ~1e-10 there


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def _rotation(axis, degrees: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * (k @ k)


@dataclass(frozen=True)
class Animation:
    """Rigid animation of one mesh. ``rotate``: about ``axis`` through ``pivot`` at
    ``degrees_per_second`` (right-hand rule); ``translate``: by ``velocity`` units per second."""

    kind: str
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    degrees_per_second: float = 0.0
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.kind not in ("rotate", "translate"):
            raise InputError(f"animation kind must be 'rotate' or 'translate', got {self.kind!r}")
        for key in ("axis", "pivot", "velocity"):
            v = np.asarray(getattr(self, key), np.float64).reshape(-1)
            if v.shape != (3,) or not (np.abs(v) <= meshio.MAX_COORD).all():
                raise InputError(f"animation {key} must be 3 numbers in [-{meshio.MAX_COORD:g}, {meshio.MAX_COORD:g}], "
                                 f"got {getattr(self, key)!r}")
            object.__setattr__(self, key, tuple(float(x) for x in v))
        if not abs(float(self.degrees_per_second)) <= MAX_DEGREES:
            raise InputError(f"animation degrees_per_second must be in [-{MAX_DEGREES:g}, {MAX_DEGREES:g}], "
                             f"got {self.degrees_per_second!r}")
        object.__setattr__(self, "degrees_per_second", float(self.degrees_per_second))
        if self.kind == "rotate" and np.linalg.norm(self.axis) < 1e-12:
            raise InputError("animation axis must be a non-zero vector")

    def reach(self, vertices: np.ndarray, t_end: float, steps: int = 64) -> float:
        """A bound on |coordinate| of `vertices` moved by this animation at any time in [0, t_end]: the
        moved mesh lies in its moved bounding box, whose largest coordinate is at a corner; a
        translation is largest at an end, a rotation is sampled and the arc between samples added."""
        v = np.asarray(vertices, np.float64)
        lo, hi = v.min(axis=0), v.max(axis=0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        times = [0.0, t_end] if self.kind == "translate" else np.linspace(0.0, t_end, steps + 1)
        reach = max(float(np.abs(corners @ self.matrix(t)[:3, :3].T + self.matrix(t)[:3, 3]).max()) for t in times)
        if self.kind == "rotate":
            r = float(np.sqrt(((corners - np.asarray(self.pivot)) ** 2).sum(axis=1)).max())
            reach += r * math.radians(abs(self.degrees_per_second * t_end) / steps)
        return reach

    def matrix(self, t: float) -> np.ndarray:
        """4x4 (column-vector) world transform at time t seconds."""
        m = np.eye(4)
        if self.kind == "rotate":
            r = _rotation(self.axis, self.degrees_per_second * t)
            p = np.asarray(self.pivot)
            m[:3, :3] = r
            m[:3, 3] = p - r @ p
        else:
            m[:3, 3] = np.asarray(self.velocity) * t
        return m


@dataclass
class Mesh:
    name: str
    vertices: np.ndarray        # (V, 3) float32, world
    faces: np.ndarray           # (F, 3) int32
    corner_normals: np.ndarray  # (F, 3, 3) float32, world, unit
    albedo: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_ALBEDO, np.float32))
    animation: Animation | None = None
    source_faces: np.ndarray | None = None  # meshio.MeshData.source_faces: file index of each triangle
    n_source_faces: int | None = None       # triangles in the file, degenerate ones included

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, np.int32).reshape(-1, 3)
        self.corner_normals = np.ascontiguousarray(self.corner_normals, np.float32).reshape(-1, 3, 3)
        self.albedo = np.ascontiguousarray(self.albedo, np.float32).reshape(3)
        if len(self.corner_normals) != len(self.faces):
            raise InputError(f"mesh '{self.name}': {len(self.corner_normals)} corner normal triples for {len(self.faces)} faces")
        if not (np.all(self.albedo >= 0) and np.all(self.albedo <= 1)):
            raise InputError(f"mesh '{self.name}': albedo must be in [0, 1], got {self.albedo.tolist()}")

    @classmethod
    def from_data(cls, name: str, data: meshio.MeshData, albedo=DEFAULT_ALBEDO, animation=None) -> "Mesh":
        return cls(name, data.vertices, data.faces, data.corner_normals, np.asarray(albedo, np.float32), animation,
                   data.source_faces, data.n_source_faces)

    @property
    def n_triangles(self) -> int:
        return int(len(self.faces))

    def at_time(self, t: float) -> "Mesh":
        """This mesh with its animation applied at time t (itself when not animated or t == 0)."""
        if self.animation is None or t == 0:
            return self
        m = self.animation.matrix(float(t))
        v = (self.vertices.astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        n = (self.corner_normals.astype(np.float64) @ m[:3, :3].T).astype(np.float32)  # rigid: R
        return replace(self, vertices=v, corner_normals=n)


@dataclass
class Scene:
    name: str
    meshes: list[Mesh]
    lighting: Lighting
    camera: Camera
    settings: dict = field(default_factory=dict)
    source: str = ""
    description: str = ""
    # bounds per time: every frame's default radius needs them (~0.6 ms each on figure1)
    _bounds: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def n_triangles(self) -> int:
        return int(sum(m.n_triangles for m in self.meshes))

    @property
    def is_animated(self) -> bool:
        return any(m.animation is not None for m in self.meshes)

    def flatten(self, t: float = 0.0):
        """(vertices (V,3) float32, faces (F,3) int32, corner_normals (F,3,3) float32,
        face_albedo (F,3) float32) of all meshes, animated at time t."""
        meshes = [m.at_time(t) for m in self.meshes]
        if not meshes:
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                    np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32))
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
        vertices = np.concatenate([m.vertices for m in meshes])
        faces = np.concatenate([m.faces + np.int32(o) for m, o in zip(meshes, offsets)]).astype(np.int32)
        normals = np.concatenate([m.corner_normals for m in meshes])
        albedo = np.concatenate([np.broadcast_to(m.albedo, (m.n_triangles, 3)) for m in meshes]).astype(np.float32)
        return vertices, faces, normals, albedo

    def face_groups(self) -> np.ndarray:
        """(F,) int32: for each flattened triangle (``flatten``) the index of its mesh."""
        return np.repeat(np.arange(len(self.meshes), dtype=np.int32), [m.n_triangles for m in self.meshes])

    def motion_to(self, t: float, t_prev: float, view: np.ndarray, view_prev: np.ndarray) -> np.ndarray:
        """(meshes, 4, 4) float64: for each mesh the rigid map taking a point of camera space at time t
        (world-to-camera matrix `view`) to where it was in camera space at time t_prev (`view_prev`):
        view_prev A(t_prev) A(t)^-1 view^-1, A the mesh's animation (identity when it has none)."""
        out = []
        inv_view = np.linalg.inv(view)
        for m in self.meshes:
            a = np.eye(4) if m.animation is None else m.animation.matrix(float(t_prev)) @ np.linalg.inv(
                m.animation.matrix(float(t)))
            out.append(view_prev @ a @ inv_view)
        return np.array(out).reshape(-1, 4, 4)

    def source_face_index(self) -> np.ndarray | None:
        """(F,) int32: for each flattened triangle its index among the scene files' triangles taken in
        mesh order (degenerate triangles, skipped on loading, keep their numbers); None when nothing
        was skipped and the flattened index is that index already."""
        if all(m.source_faces is None for m in self.meshes):
            return None
        out, base = [], 0
        for m in self.meshes:
            out.append(base + (np.arange(m.n_triangles) if m.source_faces is None else m.source_faces))
            base += m.n_source_faces if m.n_source_faces is not None else m.n_triangles
        return np.concatenate(out).astype(np.int32)

    def bounds(self, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) float64 world bounds of the referenced vertices at time t (computed once per t)."""
        if t not in self._bounds:
            self._bounds[t] = self._compute_bounds(t)
        lo, hi = self._bounds[t]
        return lo.copy(), hi.copy()

    def _compute_bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        los, his = [], []
        for m in self.meshes:
            m = m.at_time(t)
            if m.n_triangles:
                v = m.vertices[np.unique(m.faces)] if len(m.vertices) > 3 * m.n_triangles else m.vertices
                los.append(v.min(axis=0))
                his.append(v.max(axis=0))
        if not los:
            return np.zeros(3), np.zeros(3)
        return np.min(los, axis=0).astype(np.float64), np.max(his, axis=0).astype(np.float64)


# --------------------------------------------------------------------------------------------
# built-ins
# --------------------------------------------------------------------------------------------
def _build_stress() -> Scene:
    """>= 1e6 triangles: a 708x708-cell wavy terrain (1,002,528 triangles) with a high-res sphere,
    a torus and a few boxes on it; analytic normals throughout."""
    terrain = meshio.heightfield((0.0, 0.0, 0.0), 20.0, 708, amplitude=0.12, wavelength=2.5)
    meshes = [
        Mesh.from_data("terrain", terrain, (0.7, 0.7, 0.7)),
        Mesh.from_data("sphere", meshio.uv_sphere((0.0, 0.55, 0.0), 0.6, 128, 256), (0.8, 0.8, 0.8)),
        Mesh.from_data("torus", meshio.torus((1.4, 0.2, 0.6), 0.45, 0.15, 192, 64), (0.85, 0.6, 0.4)),
        Mesh.from_data("box_a", meshio.box((-1.3, 0.3, 0.4), (0.6, 0.8, 0.6)), (0.6, 0.75, 0.85)),
        Mesh.from_data("box_b", meshio.box((-0.4, 0.15, 1.2), (0.4, 0.5, 0.4)), (0.8, 0.8, 0.6)),
    ]
    cam = Camera(eye=(0.0, 2.2, 5.0), target=(0.0, 0.3, 0.0), up=(0.0, 1.0, 0.0), fov_y_deg=45.0,
                 width=DEFAULT_WIDTH, height=DEFAULT_HEIGHT, near=0.05, far=100.0)
    return Scene("stress", meshes, DEFAULT_LIGHTING, cam, {"radius": 0.5}, "stress",
                 "over 1M triangles: tessellated wavy terrain with a high-res sphere, torus and boxes")


# name -> (one-line description, TOML path or Python builder)
BUILTIN_SCENES: dict[str, tuple[str, Path | Callable[[], Scene]]] = {
    "figure1": ("seed paper Fig. 1: objects with contacts, crevices and overhangs on a ground plane; "
                "one blue and one yellow light", SCENES_DIR / "figure1.toml"),
    "corner": ("floor and two walls meeting in a right-angled inside corner", SCENES_DIR / "corner.toml"),
    "spheres": ("spheres of several radii on a plane, some touching it, some floating above",
                SCENES_DIR / "spheres.toml"),
    "bunny": ("Stanford bunny (from the warp-lang package, needs the 'usd' extra) on a ground plane",
              SCENES_DIR / "bunny.toml"),
    "stress": ("over 1,000,000 triangles: tessellated wavy terrain with a sphere, torus and boxes",
               _build_stress),
    "dynamic": ("animated: a ball circling a column and a turning slab, blue and yellow lights (try --orbit)",
                SCENES_DIR / "dynamic.toml"),
    # the horizon study's scenes (docs/horizon.md): occluders thinner than R, steps, a heightfield
    "thin": ("thin occluders (plank, panel, poles, shelf) on a floor", SCENES_DIR / "thin.toml"),
    "stairs": ("six steps against a side wall", SCENES_DIR / "stairs.toml"),
    "terrain": ("rolling heightfield terrain (a 40 x 40-quad OBJ)", SCENES_DIR / "terrain.toml"),
    "bleed": ("bright orange floor bleeding colour into a crevice between two white blocks", SCENES_DIR / "bleed.toml"),
}


def list_scenes() -> list[tuple[str, str]]:
    """[(name, one-line description)] of the built-in scenes."""
    return [(name, desc) for name, (desc, _) in BUILTIN_SCENES.items()]


def load_scene(spec, width: int | None = None, height: int | None = None, up: str | None = None,
               ground: bool | None = None) -> Scene:
    """A built-in scene name, a ``.toml`` scene file or a mesh file -> Scene. ``width``/``height``
    override the camera's image size. For a mesh file only: ``up`` (x, y or z, default y) is the
    file's up axis (USD files are first turned +Y up by their stage's upAxis), ``ground`` (default
    True) puts a ground plane under it; a scene sets both itself."""
    spec_s = str(spec)
    if up is not None and up not in UP_AXES:
        raise InputError(f"up axis: expected one of {', '.join(UP_AXES)}, got {up!r}")
    is_mesh = spec_s not in BUILTIN_SCENES and Path(spec_s).suffix.lower() in meshio.SUPPORTED_EXTENSIONS
    if (up is not None or ground is not None) and not is_mesh:
        raise InputError(f"scene '{spec_s}': an up axis and a ground apply to a bare mesh file only "
                         f"(a scene sets its own camera and ground)")
    if spec_s in BUILTIN_SCENES:
        _, src = BUILTIN_SCENES[spec_s]
        scene = src() if callable(src) else _load_toml(Path(src))
        scene.source = spec_s
    else:
        p = Path(spec_s).expanduser()
        names = ", ".join(BUILTIN_SCENES)
        try:
            exists, is_dir = p.exists(), p.is_dir()
        except OSError as e:  # a name too long for the file system, say
            raise InputError(f"scene '{spec_s}' is neither a built-in scene ({names}) nor a usable file name "
                             f"({e.strerror})") from None
        if not exists:
            raise InputError(f"scene '{spec_s}' is neither a built-in scene ({names}) nor an existing file")
        if is_dir:
            raise InputError(f"scene '{spec_s}' is a directory (expected a built-in scene name ({names}), "
                             f"a .toml scene file or a mesh file)")
        ext = p.suffix.lower()
        if ext == ".toml":
            scene = _load_toml(p)
        elif ext in meshio.SUPPORTED_EXTENSIONS:
            scene = _mesh_scene(p, up or "y", True if ground is None else bool(ground))
        else:
            raise InputError(f"scene '{spec_s}': unsupported file type '{p.suffix}' (expected a built-in scene "
                             f"({names}), a .toml scene file or a mesh: {', '.join(meshio.SUPPORTED_EXTENSIONS)})")
        scene.source = spec_s
    if width is not None or height is not None:
        scene.camera = scene.camera.with_size(width, height)
    return scene


@dataclass(frozen=True)
class DeclaredMesh:
    """A mesh's size as its scene declares it, before it is built: ``kind`` "file" or "shape",
    ``moved`` when a transform applies (shapes then need a transformed copy), ``suffix`` a file's
    extension."""
    kind: str
    triangles: int
    vertices: int
    moved: bool = False
    suffix: str = ""
    file_bytes: int = 0


def declared_meshes(spec) -> list[DeclaredMesh] | None:
    """The meshes a scene spec will build, sized from shape parameters and mesh file headers without
    building them (for the memory check before loading); None where a size is not known up front.
    Values the loader will refuse count as their defaults: the loader then names them."""
    spec_s = str(spec)
    if spec_s in BUILTIN_SCENES:
        src = BUILTIN_SCENES[spec_s][1]
        if callable(src):
            return None
        p = Path(src)
    else:
        p = Path(spec_s).expanduser()
        try:
            if not p.is_file():
                return None
        except OSError:
            return None
    if p.suffix.lower() != ".toml":
        d = meshio.declared_size(p) if p.suffix.lower() in meshio.SUPPORTED_EXTENSIONS else None
        return None if d is None else [DeclaredMesh("file", d.triangles, d.vertices, False, p.suffix.lower(),
                                                    d.file_bytes)]
    r, doc = _read_toml(p)
    meshes = doc.get("mesh", [])
    if not isinstance(meshes, list):
        return []
    out = []
    for m in meshes:
        if not isinstance(m, dict):
            continue
        moved = any(k in m for k in ("translate", "rotate_deg", "scale"))
        if "file" in m and isinstance(m["file"], str):
            try:
                f = r.file(m, "file", "file")
            except InputError:
                continue
            d = meshio.declared_size(f)
            if d is not None:
                out.append(DeclaredMesh("file", d.triangles, d.vertices, moved, f.suffix.lower(), d.file_bytes))
        elif m.get("shape") in SHAPE_PARAMS:
            t, v = shape_size(m["shape"], m)
            out.append(DeclaredMesh("shape", t, v, moved))
    return out


def shape_size(shape: str, params: dict) -> tuple[int, int]:
    """(triangles, vertices) of a shape with these parameters (as ``_make_shape`` builds it)."""
    def whole(k, default, lo, hi):
        v = params.get(k, default)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        return int(min(max(v, lo), hi)) if ok else default

    if shape == "box":
        return 12, 24
    if shape == "plane":
        n = whole("subdivisions", 1, 1, 4096)
        return 2 * n * n, (n + 1) ** 2
    s = whole("segments", 32, 3, 4096)
    if shape == "sphere":  # n_lat = s, n_lon = 2 s; single-vertex poles
        return 4 * s * (s - 1), 2 + (s - 1) * 2 * s
    if shape == "cylinder":
        return 4 * s, 4 * s + 2
    b = max(8, s // 2)
    return 2 * s * b, s * b


def _frame(lo, hi, src: str, points=None) -> Camera:
    try:
        return frame_bounds(lo, hi, DEFAULT_WIDTH, DEFAULT_HEIGHT, points=points)
    except InputError as e:
        raise InputError(f"{src}: {e}") from None


def _mesh_scene(p: Path, up: str = "y", ground: bool = True) -> Scene:
    data = meshio.load_mesh(p)
    if up != "y":
        turn = np.eye(4)
        turn[:3, :3] = UP_AXES[up]
        data = data.transformed(turn)
    meshes = [Mesh.from_data(p.stem, data, DEFAULT_ALBEDO)]
    lo, hi = (np.asarray(b, np.float64) for b in data.bounds())
    diag = float(np.linalg.norm(hi - lo))
    cam = _frame(lo, hi, f"mesh file '{p}'", data.vertices[np.unique(data.faces)])
    settings = {}
    description = f"mesh file {p.name}"
    if ground:
        centre = (0.5 * (lo[0] + hi[0]), lo[1], 0.5 * (lo[2] + hi[2]))
        size = GROUND_SIZE * diag
        meshes.append(Mesh.from_data("ground", meshio.plane(centre, size, 1), GROUND_ALBEDO))
        # the far ground stays inside the view volume; R stays the mesh's own (10% of its diagonal)
        reach = float(np.linalg.norm(np.subtract(cam.eye, centre))) + size
        cam = replace(cam, far=max(cam.far, 1.1 * reach))
        settings = {"radius": 0.1 * max(diag, 1e-6)}
        description += " on a ground plane"
    return Scene(p.stem, meshes, DEFAULT_LIGHTING, cam, settings, str(p), description)


# --------------------------------------------------------------------------------------------
# TOML scene files
# --------------------------------------------------------------------------------------------
_NUM = "a number"
SHAPE_PARAMS = {
    "box": ("size",),
    "plane": ("size", "subdivisions"),
    "sphere": ("radius", "segments"),
    "cylinder": ("radius", "height", "segments"),
    "torus": ("radius", "minor_radius", "segments"),
}
_ALL_SHAPE_PARAMS = tuple(sorted({k for v in SHAPE_PARAMS.values() for k in v}))
MESH_KEYS = ("name", "file", "shape", "crease_deg", "translate", "rotate_deg", "scale", "albedo",
             "animation") + _ALL_SHAPE_PARAMS
ANIMATION_KEYS = ("rotate_axis", "degrees_per_second", "pivot", "velocity")
LIGHT_KEYS = ("direction", "color", "angular_radius_deg")
TOP_KEYS = ("name", "description", "camera", "render", "mesh", "light", "sky", "environment")


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.src = f"scene file '{path}'"

    def err(self, key: str, msg: str) -> InputError:
        return InputError(f"{self.src}: '{key}' {msg}")

    def keys(self, table: dict, allowed, prefix: str) -> None:
        for k in table:
            if k not in allowed:
                raise InputError(f"{self.src}: unknown key '{prefix}{k}' (expected one of: {', '.join(allowed)})")

    def table(self, value, key: str, how: str = "a table") -> dict:
        if not isinstance(value, dict):
            raise self.err(key, f"must be {how}, got {_tname(value)}")
        return value

    def number(self, table, k, key, default=None, lo=-math.inf, hi=math.inf, lo_open=False, integer=False):
        if k not in table:
            return default
        v = table[k]
        what = "a whole number" if integer else _NUM
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
            raise self.err(key, f"must be {what}, got {_tname(v)} {v!r}")
        v = int(v) if integer else float(v)
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise self.err(key, f"must be {what} in {rng}, got {v!r}")
        return v

    def vec(self, table, k, key, n=3, default=None, lo=-math.inf, hi=math.inf):
        if k not in table:
            return default
        v = table[k]
        if (not isinstance(v, list) or len(v) != n
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
            raise self.err(key, f"must be a list of {n} numbers, got {_tname(v)} {v!r}")
        out = tuple(float(x) for x in v)
        if not all(math.isfinite(x) and lo <= x <= hi for x in out):
            rng = "finite" if lo == -math.inf and hi == math.inf else f"in [{lo:g}, {hi:g}]"
            raise self.err(key, f"must be a list of {n} numbers {rng}, got {v!r}")
        return out

    def num_or_vec(self, table, k, key, n, default, positive=True, nonzero=False):
        if k not in table:
            return default
        v = table[k]
        if isinstance(v, list):
            out = self.vec(table, k, key, n)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(key, f"must be a number or a list of {n} numbers, got {_tname(v)} {v!r}")
        else:
            out = (float(v),) * n
        if not all(math.isfinite(x) for x in out) or (positive and min(out) <= 0) or (nonzero and min(abs(x) for x in out) == 0):
            need = "positive" if positive else "non-zero"
            raise self.err(key, f"must be {need} (a number or a list of {n}), got {v!r}")
        return out

    def string(self, table, k, key, default=None):
        if k not in table:
            return default
        v = table[k]
        if not isinstance(v, str):
            raise self.err(key, f"must be a string, got {_tname(v)} {v!r}")
        return v

    def file(self, table, k, key) -> Path:
        s = self.string(table, k, key)
        if s is None:
            return None
        if s.startswith(WARP_PREFIX):
            try:
                import warp
            except ImportError:
                raise self.err(key, f"= '{s}' needs the warp-lang package installed") from None
            p = Path(os.path.dirname(warp.__file__)) / s[len(WARP_PREFIX):]
        else:
            p = Path(s).expanduser()
            if not p.is_absolute():
                p = self.path.parent / p
        try:
            require_file(p, f"'{p}', which")
        except InputError as e:
            raise self.err(key, f"refers to {e}") from None
        return p


def _tname(v) -> str:
    return {dict: "a table", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a float"}.get(type(v), type(v).__name__)


MAX_TOML_BYTES = 64 << 20  # a scene file describes meshes, it does not hold them


def _read_toml(path: Path) -> tuple[_Reader, dict]:
    r = _Reader(path)
    require_file(path, r.src)
    if path.stat().st_size > MAX_TOML_BYTES:
        raise InputError(f"{r.src}: {path.stat().st_size} bytes; expected a scene file of at most "
                         f"{MAX_TOML_BYTES >> 20} MB (meshes belong in mesh files)")
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{r.src}: not valid TOML ({e})") from None
    except RecursionError:
        raise InputError(f"{r.src}: not valid TOML (arrays or tables nested too deeply)") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise InputError(f"{r.src}: not valid TOML ({str(e)[:200]})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{r.src}: unreadable ({e.__class__.__name__}: {e})") from None
    return r, doc


def _load_toml(path: Path) -> Scene:
    r, doc = _read_toml(path)
    r.keys(doc, TOP_KEYS, "")
    name = r.string(doc, "name", "name", path.stem)
    description = r.string(doc, "description", "description", "")

    meshes_raw = doc.get("mesh", [])
    if not isinstance(meshes_raw, list) or not all(isinstance(m, dict) for m in meshes_raw):
        raise r.err("mesh", f"must be an array of tables ([[mesh]]), got {_tname(meshes_raw)}")
    if not meshes_raw:
        raise InputError(f"{r.src}: no [[mesh]] entries (expected at least one mesh)")
    meshes = [_read_mesh(r, m, i) for i, m in enumerate(meshes_raw)]

    settings = {}
    if "render" in doc:
        render = r.table(doc["render"], "render")
        r.keys(render, RENDER_KEYS, "render.")
        for k, v in render.items():
            if not isinstance(v, (bool, int, float, str)):
                raise r.err(f"render.{k}", f"must be a number, string or boolean, got {_tname(v)}")
            settings[k] = v

    lighting = _read_lighting(r, doc)

    if "camera" in doc:
        cam_d = dict(r.table(doc["camera"], "camera"))
        r.keys(cam_d, CAMERA_KEYS, "camera.")
        cam_d.setdefault("up", [0.0, 1.0, 0.0])
        cam_d.setdefault("width", DEFAULT_WIDTH)
        cam_d.setdefault("height", DEFAULT_HEIGHT)
        try:
            camera = camera_from_dict(cam_d, f"{r.src} [camera]")
        except InputError as e:  # Camera's own validation names only "camera"
            msg = str(e)
            if r.src not in msg:
                msg = f"{r.src} [camera]: {msg.removeprefix('camera: ')}"
            raise InputError(msg) from None
        scene = Scene(name, meshes, lighting, camera, settings, str(path), description)
    else:
        scene = Scene(name, meshes, lighting, None, settings, str(path), description)  # type: ignore[arg-type]
        lo, hi = scene.bounds()
        scene.camera = _frame(lo, hi, f"{r.src} (no [camera])")
    return scene


def _read_mesh(r: _Reader, m: dict, i: int) -> Mesh:
    pre = f"mesh[{i}]."
    r.keys(m, MESH_KEYS, pre)
    has_file, has_shape = "file" in m, "shape" in m
    if has_file == has_shape:
        raise InputError(f"{r.src}: 'mesh[{i}]' needs exactly one of 'file' or 'shape' "
                         f"(shapes: {', '.join(SHAPE_PARAMS)})")
    translate = r.vec(m, "translate", pre + "translate", default=(0.0, 0.0, 0.0), lo=-meshio.MAX_COORD,
                      hi=meshio.MAX_COORD)
    rotate = r.vec(m, "rotate_deg", pre + "rotate_deg", default=(0.0, 0.0, 0.0), lo=-MAX_DEGREES, hi=MAX_DEGREES)
    scale = r.num_or_vec(m, "scale", pre + "scale", 3, (1.0, 1.0, 1.0), positive=False, nonzero=True)
    albedo = r.vec(m, "albedo", pre + "albedo", default=DEFAULT_ALBEDO, lo=0.0, hi=1.0)

    if has_file:
        for k in _ALL_SHAPE_PARAMS:
            if k in m:
                raise r.err(pre + k, "is a shape parameter and does not apply to a 'file' mesh")
        crease = r.number(m, "crease_deg", pre + "crease_deg", None, 0.0, 180.0)
        path = r.file(m, "file", pre + "file")
        try:
            data = meshio.load_mesh(path, crease_deg=crease)
        except InputError as e:
            raise InputError(f"{r.src}: {pre}file: {e}") from None
        default_name = path.stem
    else:
        shape = r.string(m, "shape", pre + "shape")
        if shape not in SHAPE_PARAMS:
            raise r.err(pre + "shape", f"must be one of {', '.join(SHAPE_PARAMS)}, got {shape!r}")
        if "crease_deg" in m:
            raise r.err(pre + "crease_deg", "applies only to 'file' meshes (shapes have analytic normals)")
        for k in _ALL_SHAPE_PARAMS:
            if k in m and k not in SHAPE_PARAMS[shape]:
                raise r.err(pre + k, f"does not apply to shape '{shape}' (its parameters: {', '.join(SHAPE_PARAMS[shape])})")
        with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: refused just below
            data = _make_shape(r, m, shape, pre)
        default_name = shape
    name = r.string(m, "name", pre + "name", f"{default_name}{i}")

    mat = _trs_matrix(translate, rotate, scale)
    moved = not np.allclose(mat, np.eye(4))
    where = f"{r.src}: 'mesh[{i}]' ({'translate, rotate_deg, scale' if moved else 'its shape parameters'})"
    if moved:
        with np.errstate(over="ignore", invalid="ignore"):
            try:
                data = data.transformed(mat)
            except InputError as e:
                raise InputError(f"{where}: {e}") from None
    if moved or has_shape:  # a file's own vertices were checked as it loaded
        data = meshio.checked_placement(data, where)

    anim = None
    if "animation" in m:
        a = r.table(m["animation"], pre + "animation", "a table ([mesh.animation])")
        apre = pre + "animation."
        r.keys(a, ANIMATION_KEYS, apre)
        rot = "rotate_axis" in a or "degrees_per_second" in a or "pivot" in a
        if rot and "velocity" in a:
            raise InputError(f"{r.src}: '{pre}animation' mixes rotation (rotate_axis, degrees_per_second, pivot) "
                             f"and translation (velocity); give one")
        if rot:
            if "degrees_per_second" not in a:
                raise InputError(f"{r.src}: '{apre}degrees_per_second' is required for a rotation")
            axis = r.vec(a, "rotate_axis", apre + "rotate_axis", default=(0.0, 1.0, 0.0))
            if np.linalg.norm(axis) < 1e-12:
                raise r.err(apre + "rotate_axis", "must be a non-zero vector")
            anim = Animation("rotate", axis=axis,
                             degrees_per_second=r.number(a, "degrees_per_second", apre + "degrees_per_second",
                                                         lo=-MAX_DEGREES, hi=MAX_DEGREES),
                             pivot=r.vec(a, "pivot", apre + "pivot", default=translate, lo=-meshio.MAX_COORD,
                                         hi=meshio.MAX_COORD))
        elif "velocity" in a:
            anim = Animation("translate", velocity=r.vec(a, "velocity", apre + "velocity", lo=-meshio.MAX_COORD,
                                                         hi=meshio.MAX_COORD))
        else:
            raise InputError(f"{r.src}: '{pre}animation' is empty (expected {', '.join(ANIMATION_KEYS)})")
    return Mesh.from_data(name, data, albedo, anim)


def _make_shape(r: _Reader, m: dict, shape: str, pre: str) -> meshio.MeshData:
    def num(k, default, integer=False, lo=0.0, lo_open=True, hi=math.inf):
        return r.number(m, k, pre + k, default, lo=lo, hi=hi, lo_open=lo_open, integer=integer)

    if shape == "box":
        return meshio.box((0, 0, 0), r.num_or_vec(m, "size", pre + "size", 3, (1.0, 1.0, 1.0)))
    if shape == "plane":
        return meshio.plane((0, 0, 0), r.num_or_vec(m, "size", pre + "size", 2, (1.0, 1.0)),
                            num("subdivisions", 1, integer=True, lo=1, lo_open=False, hi=4096))
    segments = num("segments", 32, integer=True, lo=3, lo_open=False, hi=4096)
    radius = num("radius", 0.5)
    if shape == "sphere":
        return meshio.uv_sphere((0, 0, 0), radius, segments, 2 * segments)
    if shape == "cylinder":
        return meshio.cylinder((0, 0, 0), radius, num("height", 1.0), segments)
    minor = num("minor_radius", 0.3 * radius)
    if minor >= radius:
        raise r.err(pre + "minor_radius", f"must be smaller than radius ({radius:g}), got {minor:g}")
    return meshio.torus((0, 0, 0), radius, minor, segments, max(8, segments // 2))


def _trs_matrix(translate, rotate_deg, scale) -> np.ndarray:
    rx, ry, rz = (math.radians(a) for a in rotate_deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    m = np.eye(4)
    rot = Rz @ Ry @ Rx
    rot[np.abs(rot) < 1e-15] = 0.0  # exact zeros for right angles (cos 90 = 6e-17), before scaling
    m[:3, :3] = rot @ np.diag(scale)
    m[:3, 3] = translate
    return m


def _read_lighting(r: _Reader, doc: dict) -> Lighting:
    if not any(k in doc for k in ("light", "sky", "environment")):
        return DEFAULT_LIGHTING
    lights_raw = doc.get("light", [])
    if not isinstance(lights_raw, list) or not all(isinstance(x, dict) for x in lights_raw):
        raise r.err("light", f"must be an array of tables ([[light]]), got {_tname(lights_raw)}")
    lights = []
    for i, l in enumerate(lights_raw):
        pre = f"light[{i}]."
        r.keys(l, LIGHT_KEYS, pre)
        if "direction" not in l:
            raise InputError(f"{r.src}: '{pre}direction' is required")
        d = r.vec(l, "direction", pre + "direction")
        if np.linalg.norm(d) < 1e-12:
            raise r.err(pre + "direction", "must be a non-zero vector")
        c = r.vec(l, "color", pre + "color", default=(1.0, 1.0, 1.0), lo=0.0, hi=MAX_RADIANCE)
        a = r.number(l, "angular_radius_deg", pre + "angular_radius_deg", 5.0, MIN_ANGULAR_RADIUS_DEG, 90.0)
        try:
            lights.append(DistantLight(d, c, a))
        except InputError as e:
            raise InputError(f"{r.src}: light[{i}]: {e}") from None
    sky = (0.0, 0.0, 0.0)
    if "sky" in doc:
        s = r.table(doc["sky"], "sky")
        r.keys(s, ("color",), "sky.")
        sky = r.vec(s, "color", "sky.color", default=(0.0, 0.0, 0.0), lo=0.0, hi=MAX_RADIANCE)
    env = None
    if "environment" in doc:
        e = r.table(doc["environment"], "environment")
        r.keys(e, ("file", "scale"), "environment.")
        if "file" not in e:
            raise InputError(f"{r.src}: 'environment.file' is required")
        p = r.file(e, "file", "environment.file")
        scale = r.number(e, "scale", "environment.scale", 1.0, lo=0.0, hi=MAX_RADIANCE)
        try:
            env = Environment(str(p), scale)
        except InputError as ex:
            raise InputError(f"{r.src}: environment.file: {ex}") from None
    try:
        return Lighting(tuple(lights), sky, env)
    except InputError as ex:
        raise InputError(f"{r.src}: {ex}") from None
