"""Triangle meshes: loading (PLY, OBJ, STL, GLB/GLTF, OFF, USD), validation, shading normals and
procedural shapes.

Everything that leaves this module is a :class:`MeshData`: float32 vertices, int32 triangles and a
unit shading normal for every face corner. Input is validated here, at the boundary; every problem
with a file is an :class:`~warp_sshao.errors.InputError` whose one-line message names the file.

Shading normals
---------------
A file's own normals are used only where the file really stores them:

* PLY, OBJ, GLB/GLTF: the file is parsed with trimesh's raw format loader
  (``trimesh.exchange.load.mesh_loaders``), which returns constructor keyword arguments; a
  ``vertex_normals`` entry there exists only when the file had ``nx/ny/nz`` properties (PLY),
  ``vn`` records referenced by the faces (OBJ) or a ``NORMAL`` attribute (glTF). Those arrays are
  taken straight from the loader, before any ``Trimesh`` object (whose ``vertex_normals`` silently
  computes normals when there are none) is involved. Meshes are built with ``process=False`` so
  vertex order, and hence the normal arrays, stay aligned. Scene graphs are flattened with each
  node's transform applied (the equivalent of ``trimesh.load(..., force='mesh')``, done here so the
  per-geometry normals survive); normals go through the inverse transpose.
* STL (facet normals only) and OFF carry no shading normals.
* USD: ``primvars:normals`` or the ``normals`` attribute of each ``UsdGeom.Mesh`` (vertex, varying,
  faceVarying, uniform or constant interpolation).

Corners without usable file normals (none stored, or zero/non-finite) get :func:`crease_normals`,
computed on the position-welded mesh so that UV seams or STL's unshared vertices do not show up as
hard edges.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, capture_native_stderr

TRIMESH_EXTENSIONS = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")
USD_EXTENSIONS = (".usd", ".usda", ".usdc", ".usdz")
SUPPORTED_EXTENSIONS = TRIMESH_EXTENSIONS + USD_EXTENSIONS
DEFAULT_CREASE_DEG = 30.0
# Largest accepted |coordinate| of a vertex. The float32 kernels form squared cross products of
# edges (~length^4: geometric normals overflow from ~4e9) and cubes of camera-space distances (ray /
# triangle determinants, ~7e12), then segfault on the resulting inf/NaN. Cameras may be 10x farther out
# (camera.MAX_CAMERA_COORD), which leaves room for the automatic framing of the largest meshes.
MAX_COORD = 1e8


@dataclass
class MeshData:
    vertices: np.ndarray        # (V, 3) float32
    faces: np.ndarray           # (F, 3) int32
    corner_normals: np.ndarray  # (F, 3, 3) float32, unit shading normal per face corner
    n_degenerate_skipped: int = 0
    # (F,) int32: each kept triangle's index among the file's triangles (None: the same order, nothing
    # skipped), so prim_index outputs can name the file's triangles
    source_faces: np.ndarray | None = None

    def source_face_index(self) -> np.ndarray:
        return np.arange(len(self.faces), dtype=np.int32) if self.source_faces is None else self.source_faces

    @property
    def n_source_faces(self) -> int:
        return len(self.faces) + self.n_degenerate_skipped

    @property
    def n_triangles(self) -> int:
        return int(len(self.faces))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        used = self.vertices[self.faces.ravel()] if len(self.faces) else self.vertices
        return used.min(axis=0), used.max(axis=0)

    def transformed(self, matrix) -> "MeshData":
        """Apply a 4x4 (column-vector) affine transform; normals use the inverse transpose and the
        winding is flipped for mirroring transforms so geometric and shading normals stay aligned."""
        v, f, n = transform_arrays(self.vertices, self.faces, self.corner_normals, matrix)
        return MeshData(v, f, n, self.n_degenerate_skipped, self.source_faces)


# --------------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------------
def _unit_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised rows (zero or non-finite rows become zero) and a mask of rows that had a usable
    length."""
    a = np.asarray(a)
    norm = np.sqrt(np.einsum("...i,...i->...", a, a))
    ok = np.isfinite(norm) & (norm > 1e-20)
    inv = np.divide(1.0, norm, out=np.zeros_like(norm), where=ok)
    return a * inv[..., None], ok


def transform_arrays(vertices, faces, corner_normals, matrix):
    m = np.asarray(matrix, np.float64)
    lin = m[:3, :3]
    v = np.asarray(vertices, np.float64) @ lin.T + m[:3, 3]
    n = np.asarray(corner_normals, np.float64)
    det = np.linalg.det(lin)
    if not np.isfinite(det) or abs(det) < 1e-300:
        raise InputError(f"transform {m.tolist()} is singular")
    n, _ = _unit_rows(n @ np.linalg.inv(lin))  # (inv(L)^T n) as row vectors: n @ inv(L)
    f = np.asarray(faces, np.int32)
    if det < 0:
        f = f[:, ::-1]
        n = n[:, ::-1]
    return v.astype(np.float32), np.ascontiguousarray(f), np.ascontiguousarray(n, dtype=np.float32)


def _cross(a, b):
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def face_normals(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """(unit face normals (F,3) float64, doubled areas (F,))."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    p0 = v[f[:, 0]]
    c = _cross(v[f[:, 1]] - p0, v[f[:, 2]] - p0)
    area2 = np.sqrt(np.einsum("ij,ij->i", c, c))
    n = c * np.divide(1.0, area2, out=np.zeros_like(area2), where=area2 > 0)[:, None]
    return n, area2


def corner_angles(vertices, faces, area2=None) -> np.ndarray:
    """(F, 3) interior angle of every face corner, radians (all |cross| equal twice the area)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e01, e12, e20 = p1 - p0, p2 - p1, p0 - p2
    if area2 is None:
        c = _cross(e01, -e20)
        area2 = np.sqrt(np.einsum("ij,ij->i", c, c))
    dots = np.stack([-np.einsum("ij,ij->i", e01, e20),
                     -np.einsum("ij,ij->i", e12, e01),
                     -np.einsum("ij,ij->i", e20, e12)], axis=1)
    return np.arctan2(area2[:, None], dots)


_PAIR_CHUNK = 1 << 22  # pairs processed per step (bounds memory)
_BIG_DEGREE = 2048     # vertices with more incident corners take the dense (BLAS) path
_FACE_CHUNK = 1 << 20  # triangles per step of the float32 degeneracy test (~75 MB of temporaries)


def crease_normals(vertices, faces, crease_deg: float = DEFAULT_CREASE_DEG) -> np.ndarray:
    """Per-corner shading normals (F, 3, 3) float32.

    The normal at corner (f, c) with vertex v is the angle-weighted average of the normals of the
    faces g around v (including f itself) whose normal is within ``crease_deg`` of f's normal:
    ``sum_g angle_g(v) * n_g`` over ``dot(n_f, n_g) >= cos(crease_deg)``, normalised. A box stays
    flat-shaded, a finely tessellated sphere is smooth. Topology is taken as given (vertices are
    shared by index; weld coincident positions first if needed).

    Vectorised: corners are sorted by vertex and vertices are batched by degree d; each batch is a
    (m, d, d) batched matrix product of face normals (the crease test) followed by a (m, d, d) x
    (m, d, 3) product with the weighted normals, in chunks of bounded size (``sum(degree^2)``
    work in all). Vertices of degree above ``_BIG_DEGREE`` are done one at a time on grouped normals
    (see `_big_vertex`).
    Zero-area faces (no normal) accept every neighbour; a corner whose sum vanishes falls back to
    its face normal, then to +Z.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    nf = len(f)
    if nf == 0:
        return np.zeros((0, 3, 3), np.float32)
    fn, area2 = face_normals(v, f)
    has_n = area2 > 0
    w = corner_angles(v, f, area2).ravel()
    w = np.where(np.isfinite(w), w, 0.0)
    cos_t = math.cos(math.radians(float(crease_deg)))

    cv = f.ravel()
    order = np.argsort(cv, kind="stable")
    sv = cv[order]
    # group boundaries in sorted order
    starts_mask = np.empty(len(sv), bool)
    starts_mask[0] = True
    starts_mask[1:] = sv[1:] != sv[:-1]
    gstart = np.flatnonzero(starts_mask)
    gsize = np.diff(np.append(gstart, len(sv)))

    sf = order // 3                                   # face of each sorted corner
    sfn = fn.astype(np.float32)[sf]                   # its face normal
    shas = has_n[sf]
    swn = sfn * w.astype(np.float32)[order][:, None]  # weighted normal it contributes
    acc = np.zeros((len(sv), 3), np.float32)

    # Vertices are batched by degree d: for m vertices, (m, d, d) normal dot products by batched
    # matrix product, masked by the crease test, times the (m, d, 3) weighted normals.
    for d in np.unique(gsize):
        d = int(d)
        gs = gstart[gsize == d]
        if d <= _BIG_DEGREE:
            step = max(1, _PAIR_CHUNK // (d * d))
            for a in range(0, len(gs), step):
                idx = gs[a:a + step, None] + np.arange(d)  # (m, d) sorted positions
                nrm = sfn[idx]
                mask = np.matmul(nrm, nrm.transpose(0, 2, 1)) >= cos_t - 1e-6
                mask |= ~shas[idx][:, :, None]
                acc[idx] = np.matmul(mask.astype(np.float32), swn[idx])
        else:
            for s in gs:
                acc[s:s + d] = _big_vertex(sfn[s:s + d], swn[s:s + d], cos_t)

    out = np.empty((len(sv), 3), np.float32)
    out[order] = acc
    out, ok = _unit_rows(out)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        out[bad] = np.where(has_n[bad // 3, None], fn[bad // 3], [0.0, 0.0, 1.0])
    return out.reshape(nf, 3, 3).astype(np.float32, copy=False)


def _big_vertex(nrm: np.ndarray, wn: np.ndarray, cos_t: float) -> np.ndarray:
    """Crease sums for the d corners of one very high-degree vertex (e.g. the centre of a
    fan-triangulated n-gon). Face normals are grouped by their value quantised to 1/4096 (the
    crease test uses each group's mean normal: exact but for faces within ~0.01 degrees of the
    threshold), then the test is a (groups x groups) matrix in row blocks."""
    key = np.round(nrm * 4096.0).astype(np.int32)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    u = int(inv.max()) + 1
    rep = np.stack([np.bincount(inv, weights=nrm[:, k], minlength=u) for k in range(3)], 1)
    gw = np.stack([np.bincount(inv, weights=wn[:, k], minlength=u) for k in range(3)], 1).astype(np.float32)
    rep, has = _unit_rows(rep.astype(np.float32))
    gacc = np.empty((u, 3), np.float32)
    for r0 in range(0, u, _BIG_DEGREE):
        r1 = min(u, r0 + _BIG_DEGREE)
        mask = (rep[r0:r1] @ rep.T) >= cos_t - 1e-6
        mask |= ~has[r0:r1, None]
        gacc[r0:r1] = mask.astype(np.float32) @ gw
    return gacc[inv]


def weld_positions(vertices) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with bit-identical positions: (unique vertices, inverse index)."""
    v = np.ascontiguousarray(np.asarray(vertices, np.float32) + np.float32(0.0))  # -0 -> +0
    key = v.view(np.dtype((np.void, v.dtype.itemsize * 3))).ravel()
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return v[first], inverse.ravel()


def degenerate_faces(vertices32, faces) -> np.ndarray:
    """(F,) bool: triangles with repeated indices or (numerically) zero area at the float32 precision
    the kernels see. In chunks, so that a transform's check of a large shape stays small."""
    f = np.asarray(faces)
    out = np.empty(len(f), bool)
    for a in range(0, len(f), _FACE_CHUNK):
        fc = f[a:a + _FACE_CHUNK]
        e = np.asarray(vertices32, np.float32)[fc].astype(np.float64)  # (m, 3, 3)
        c = _cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0])
        area2 = np.sqrt(np.einsum("ij,ij->i", c, c))
        longest2 = np.max(np.sum((e - np.roll(e, 1, axis=1)) ** 2, axis=-1), axis=1)
        repeated = (fc[:, 0] == fc[:, 1]) | (fc[:, 1] == fc[:, 2]) | (fc[:, 0] == fc[:, 2])
        out[a:a + len(fc)] = repeated | ~(area2 > 1e-12 * longest2) | (longest2 == 0)
    return out


MIN_SPAN_STEPS = 16  # a mesh spans at least this many float32 steps at its coordinates
MIN_SPAN = 1e-9  # and this much: the float32 kernels form ~length^4 (cross products squared)


def check_resolvable(vertices32, src: str) -> None:
    """Refuse geometry that float32 cannot resolve where it lies: a box 1 unit wide at x = 9e7, where
    float32 steps are 8 units, collapses (the kernels then see nothing)."""
    v = np.asarray(vertices32, np.float32)
    if not len(v):
        return
    lo, hi = v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)
    reach = float(max(np.abs(lo).max(), np.abs(hi).max()))
    span = float(np.linalg.norm(hi - lo))
    step = float(np.spacing(np.float32(reach)))
    if 0.0 < span < MIN_SPAN:
        raise InputError(f"{src}: the geometry spans {span:.3g}; expected at least {MIN_SPAN:g} (the float32 "
                         f"kernels square and cube lengths): scale it up")
    if span < MIN_SPAN_STEPS * step:
        raise InputError(f"{src}: the geometry spans {span:.3g} at coordinates up to {reach:.3g}, where float32 "
                         f"resolves steps of {step:.3g}; expected a span of at least {MIN_SPAN_STEPS * step:.3g} "
                         f"(move it nearer the origin or scale it up)")


def checked_placement(data: "MeshData", src: str) -> "MeshData":
    """`data` after a transform or a procedural build: finite, within +-MAX_COORD, and with its
    triangles that collapsed at float32 precision dropped (counted, as a file's are); an InputError
    naming `src` when nothing is left."""
    v = data.vertices
    reach = float(np.abs(v).max()) if len(v) and np.isfinite(v).all() else (0.0 if not len(v) else math.inf)
    if reach > MAX_COORD:
        raise InputError(f"{src} puts vertices at {reach:.3g}, beyond the supported +-{MAX_COORD:g}")
    check_resolvable(v, src)
    deg = degenerate_faces(v, data.faces)
    n_deg = int(deg.sum())
    if n_deg == 0:
        return data
    if n_deg == len(deg):
        raise InputError(f"{src}: all {n_deg} triangles collapse to zero area at float32 precision (vertices "
                         f"reach {reach:.3g}); expected geometry larger than float32's spacing there")
    keep = ~deg
    src_faces = data.source_face_index()[keep]
    return MeshData(data.vertices, np.ascontiguousarray(data.faces[keep]), np.ascontiguousarray(data.corner_normals[keep]),
                    data.n_degenerate_skipped + n_deg, src_faces.astype(np.int32))


# --------------------------------------------------------------------------------------------
# assembling and validating parts
# --------------------------------------------------------------------------------------------
@dataclass
class _Part:
    vertices: np.ndarray      # (V,3) float64
    faces: np.ndarray         # (F,3) int64
    normals: np.ndarray | None  # (F,3,3) per corner, NaN where unknown, or None


def _finish(parts: list[_Part], src: str, crease_deg: float | None) -> MeshData:
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise InputError(f"{src}: contains no triangles (expected at least one face)")
    verts, faces, norms, offset = [], [], [], 0
    any_file_normals = False
    for p in parts:
        if p.faces.ndim != 2 or p.faces.shape[1] != 3:
            raise InputError(f"{src}: faces must be triangles, got array of shape {p.faces.shape}")
        nv = len(p.vertices)
        if p.faces.min() < 0 or p.faces.max() >= nv:
            bad = p.faces[(p.faces < 0) | (p.faces >= nv)].ravel()[0]
            raise InputError(f"{src}: face index {int(bad)} out of range (expected 0..{nv - 1})")
        verts.append(p.vertices)
        faces.append(p.faces + offset)
        if p.normals is None:
            norms.append(np.full((len(p.faces), 3, 3), np.nan))
        else:
            norms.append(p.normals)
            any_file_normals = True
        offset += nv
    v = np.concatenate(verts).astype(np.float64)
    f = np.concatenate(faces)
    n = np.concatenate(norms)
    if not np.isfinite(v).all():
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise InputError(f"{src}: vertex {bad} is {v[bad].tolist()} (expected finite coordinates)")
    if np.abs(v).max() > MAX_COORD:
        raise InputError(f"{src}: vertex coordinates reach {np.abs(v).max():.3g}, beyond the supported "
                         f"+-{MAX_COORD:g} (the float32 kernels would overflow)")
    if len(f) > np.iinfo(np.int32).max // 3 or len(v) > np.iinfo(np.int32).max:
        raise InputError(f"{src}: too many vertices/faces for int32 indices")
    v32 = v.astype(np.float32)
    check_resolvable(v32[np.unique(f)] if len(v32) > 3 * len(f) else v32, src)

    degenerate = degenerate_faces(v32, f)
    n_deg = int(degenerate.sum())
    if n_deg == len(f):
        raise InputError(f"{src}: all {len(f)} triangles are degenerate (zero area at float32 precision); "
                         f"expected at least one real triangle")
    keep = ~degenerate
    welded_v, inverse = weld_positions(v32)
    f, n = f[keep], n[keep]
    wf = inverse[f]

    if any_file_normals and crease_deg is None:
        n, ok = _unit_rows(np.where(np.isfinite(n), n, 0.0))
    else:  # no normals in the file, or an explicit crease angle overrides them
        ok = np.zeros(n.shape[:2], bool)
    if not ok.all():
        cn = crease_normals(welded_v, wf, DEFAULT_CREASE_DEG if crease_deg is None else crease_deg)
        n = np.where(ok[..., None], n, cn)
    return MeshData(np.ascontiguousarray(v32), np.ascontiguousarray(f, dtype=np.int32),
                    np.ascontiguousarray(n, dtype=np.float32), n_deg,
                    np.nonzero(keep)[0].astype(np.int32) if n_deg else None)


def from_arrays(vertices, faces, corner_normals=None, source: str = "mesh", crease_deg: float | None = None) -> MeshData:
    """Validate in-memory arrays exactly like a loaded file (corner_normals optional, (F,3,3))."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    n = None if corner_normals is None else np.asarray(corner_normals, np.float64).reshape(-1, 3, 3)
    return _finish([_Part(v, f, n)], source, crease_deg)


# --------------------------------------------------------------------------------------------
# file readers
# --------------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------------
# declared sizes: what a file says it holds, read without parsing its geometry
# --------------------------------------------------------------------------------------------
_HEADER_LIMIT = 1 << 16  # bytes of a PLY/OFF header or a GLB JSON chunk looked at
_SCAN_BLOCK = 1 << 24
_COUNT_LIMIT = 2 << 30  # text files counted record by record up to this size
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


@dataclass(frozen=True)
class DeclaredSize:
    """What a mesh file declares: triangles (a lower bound where polygons are counted as one), vertices,
    and for binary PLY the fewest bytes its data can take."""
    triangles: int
    vertices: int
    faces: int | None = None
    min_bytes: int | None = None
    file_bytes: int = 0


def declared_size(path) -> DeclaredSize | None:
    """The size a mesh file declares in its header (PLY, OFF, binary STL, GLB/GLTF, USD face counts)
    or by its records (OBJ, ASCII STL), for the memory estimate before loading; None when the file
    gives no usable count (a corrupt header: the loader then reports it)."""
    p = Path(path)
    ext = p.suffix.lower()
    readers = {".ply": _ply_size, ".off": _off_size, ".stl": _stl_size, ".obj": _obj_size,
               ".glb": _gltf_size, ".gltf": _gltf_size, **{e: _usd_size for e in USD_EXTENSIONS}}
    try:
        size = p.stat().st_size
        d = readers[ext](p) if ext in readers else None
    except (OSError, ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError, RecursionError):
        return None
    if d is None:
        return None
    # A header cannot declare more than the file holds (a lying or truncated header is the loader's to
    # report): at least 3 bytes per triangle and 6 per vertex in any of these formats.
    return DeclaredSize(min(d.triangles, size // 3), min(d.vertices, size // 6), d.faces, d.min_bytes, size)


def _ply_size(p: Path) -> DeclaredSize | None:
    with open(p, "rb") as fh:
        head = fh.read(_HEADER_LIMIT)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    lines = head[:end].decode("ascii", "replace").splitlines()
    binary = any(l.startswith("format binary") for l in lines)
    counts, sizes, cur = {}, {}, None
    for line in lines:
        t = line.split()
        if len(t) >= 3 and t[0] == "element":
            cur = t[1]
            counts[cur], sizes[cur] = int(t[2]), 0
        elif len(t) >= 3 and t[0] == "property" and cur is not None:
            if t[1] == "list" and len(t) >= 5:  # at least one count and three indices per face
                sizes[cur] += _PLY_SIZES.get(t[2], 1) + 3 * _PLY_SIZES.get(t[3], 1)
            else:
                sizes[cur] += _PLY_SIZES.get(t[1], 1)
    nv, nf = counts.get("vertex", 0), counts.get("face", 0)
    data_start = end + len(b"end_header") + 1
    min_bytes = data_start + sum(counts[k] * sizes[k] for k in counts) if binary else None
    return DeclaredSize(nf, nv, nf, min_bytes)


def _off_size(p: Path) -> DeclaredSize | None:
    with open(p, "rb") as fh:
        head = fh.read(_HEADER_LIMIT).decode("ascii", "replace")
    tokens = []
    for line in head.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            tokens += line.split()
        if len(tokens) >= 3:
            break
    if not tokens or not tokens[0].endswith("OFF"):
        return None
    nums = tokens[1:] if tokens[0] != "OFF" or len(tokens) > 1 else []
    if len(nums) < 2:
        return None
    nv, nf = int(nums[0]), int(nums[1])
    return DeclaredSize(nf, nv, nf)


def _stl_size(p: Path) -> DeclaredSize:
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(84)
    if len(head) == 84:
        n = int.from_bytes(head[80:84], "little")
        if 84 + 50 * n == size:
            return DeclaredSize(n, 3 * n)
    if size > _COUNT_LIMIT:  # ~250 bytes per ASCII facet
        return DeclaredSize(size // 250, 3 * (size // 250))
    n = _count_records(p, (b"facet normal",))[0]
    return DeclaredSize(n, 3 * n)


def _obj_size(p: Path) -> DeclaredSize:
    size = p.stat().st_size
    if size > _COUNT_LIMIT:  # not worth reading twice: ~30 bytes per face line and its vertex share
        return DeclaredSize(size // 30, size // 60)
    nf, nv = _count_records(p, (b"\nf ", b"\nv "))
    return DeclaredSize(nf, nv)


def _count_records(p: Path, needles: tuple[bytes, ...]) -> list[int]:
    """Occurrences of each needle in the file, read in blocks (the first line counts as following a
    newline)."""
    counts = [0] * len(needles)
    keep = max(len(n) for n in needles) - 1
    prev = b"\n"
    with open(p, "rb") as fh:
        while block := fh.read(_SCAN_BLOCK):
            buf = prev + block
            for i, n in enumerate(needles):  # those wholly inside `prev` were counted with the last block
                counts[i] += buf.count(n) - prev.count(n)
            prev = buf[-keep:]
    return counts


def _gltf_size(p: Path) -> DeclaredSize | None:
    import json

    ext = p.suffix.lower()
    with open(p, "rb") as fh:
        if ext == ".glb":
            head = fh.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                return None
            n = int.from_bytes(head[12:16], "little")
            if n > 64 * _HEADER_LIMIT:
                return None
            doc = json.loads(fh.read(n))
        else:
            if p.stat().st_size > 64 * _HEADER_LIMIT:
                return None
            doc = json.loads(fh.read())
    acc = doc.get("accessors", [])
    per_mesh = []
    for m in doc.get("meshes", []):
        tris = verts = 0
        for prim in m.get("primitives", []):
            mode = prim.get("mode", 4)
            nv = int(acc[prim["attributes"]["POSITION"]]["count"])
            ni = int(acc[prim["indices"]]["count"]) if "indices" in prim else nv
            tris += ni // 3 if mode == 4 else max(ni - 2, 0) if mode in (5, 6) else 0
            verts += nv
        per_mesh.append((tris, verts))
    uses = [n["mesh"] for n in doc.get("nodes", []) if "mesh" in n] or range(len(per_mesh))
    return DeclaredSize(sum(per_mesh[u][0] for u in uses), sum(per_mesh[u][1] for u in uses))


def _usd_size(p: Path) -> DeclaredSize | None:
    try:
        from pxr import Usd, UsdGeom
    except ImportError:
        return None
    with capture_native_stderr():
        stage = Usd.Stage.Open(str(p))
        if stage is None:
            return None
        tris = verts = 0
        for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
            if prim.IsA(UsdGeom.Mesh):
                mesh = UsdGeom.Mesh(prim)
                counts = mesh.GetFaceVertexCountsAttr().Get()
                pts = mesh.GetPointsAttr().Get()
                if counts is not None:
                    tris += int(np.maximum(np.asarray(counts, np.int64) - 2, 0).sum())
                verts += 0 if pts is None else len(pts)
    return DeclaredSize(tris, verts)


def load_mesh(path, crease_deg: float | None = None) -> MeshData:
    """Load a triangle mesh file (see the module docstring for formats and normals).

    ``crease_deg=None`` uses the file's normals where present and crease normals with
    ``DEFAULT_CREASE_DEG`` elsewhere; a number recomputes all normals with that crease angle.
    """
    p = Path(path)
    src = f"mesh file '{p}'"
    if not p.exists():
        raise InputError(f"{src} does not exist")
    if not p.is_file():
        raise InputError(f"{src} is not a regular file")
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise InputError(f"{src}: unsupported extension '{p.suffix}' (supported: {', '.join(SUPPORTED_EXTENSIONS)})")
    if crease_deg is not None:
        if isinstance(crease_deg, bool) or not isinstance(crease_deg, (int, float)) or not 0.0 <= crease_deg <= 180.0:
            raise InputError(f"{src}: crease_deg must be a number in [0, 180], got {crease_deg!r}")
    size = p.stat().st_size
    if size == 0:
        raise InputError(f"{src}: file is empty (expected {ext[1:].upper()} mesh data)")
    declared = declared_size(p) if ext in (".ply", ".off") else None
    if declared is not None and declared.min_bytes is not None and size < declared.min_bytes:
        raise InputError(f"{src}: truncated: the header declares {declared.vertices} vertices and {declared.faces} "
                         f"faces, at least {declared.min_bytes} bytes, but the file has {size}")
    if ext == ".obj":
        _check_obj_indices(p, src)
    if ext in USD_EXTENSIONS:
        parts = _read_usd(p, src)
    else:
        parts = _read_trimesh(p, ext, src)
    if declared is not None:
        nv, nf = sum(len(q.vertices) for q in parts), sum(len(q.faces) for q in parts)
        if nv < declared.vertices or nf < declared.faces:  # every face gives at least one triangle
            raise InputError(f"{src}: truncated: the header declares {declared.vertices} vertices and "
                             f"{declared.faces} faces, found {nv} vertices and {nf} triangles")
    return _finish(parts, src, crease_deg)


_OBJ_ZERO = re.compile(rb"(?m)^[ \t]*f(?:[ \t]+[^ \t\r\n]+)*?[ \t]+-?0+(?=[/ \t\r\n]|$)")


def _check_obj_indices(p: Path, src: str) -> None:
    """OBJ indices count from 1 (negative: relative to the end); trimesh reads 0 as the last vertex."""
    prev, line_no = b"", 0
    with open(p, "rb") as fh:
        while block := fh.read(_SCAN_BLOCK):
            buf = prev + block
            cut = buf.rfind(b"\n") + 1 or len(buf)
            m = _OBJ_ZERO.search(buf, 0, cut)
            if m:
                line = line_no + buf.count(b"\n", 0, m.start()) + 1
                text = buf[m.start():buf.find(b"\n", m.start()) if b"\n" in buf[m.start():] else len(buf)]
                raise InputError(f"{src}: line {line}: face index 0 in {text.decode(errors='replace').strip()[:80]!r} "
                                 f"(OBJ indices count from 1, or from -1 backwards)")
            line_no += buf.count(b"\n", 0, cut)
            prev = buf[cut:]
    if prev and _OBJ_ZERO.search(prev):
        raise InputError(f"{src}: line {line_no + 1}: face index 0 (OBJ indices count from 1, or from -1 backwards)")


def _read_trimesh(p: Path, ext: str, src: str) -> list[_Part]:
    import trimesh
    from trimesh.exchange.load import mesh_loaders
    from trimesh.resolvers import FilePathResolver

    ftype = ext[1:]
    try:
        with open(p, "rb") as fh:
            kw = mesh_loaders[ftype](file_obj=fh, file_type=ftype, resolver=FilePathResolver(str(p)))
        if not isinstance(kw, dict):
            raise ValueError("loader returned no geometry")
        if "geometry" not in kw:
            if "faces" not in kw or kw.get("faces") is None:
                return []
            kw = {"geometry": {"mesh": kw}}
        geometry = {}
        for name, g in kw["geometry"].items():
            if not isinstance(g, dict) or g.get("faces") is None or g.get("vertices") is None:
                continue  # point clouds, paths: no triangles
            g = dict(g)
            normals = g.pop("vertex_normals", None)
            g.pop("face_normals", None)
            g["process"] = False
            g["validate"] = False
            meta = dict(g.get("metadata") or {})
            meta["_warp_sshao_file_normals"] = None if normals is None else np.asarray(normals, np.float64)
            g["metadata"] = meta
            geometry[name] = trimesh.Trimesh(**g)
        scene = trimesh.Scene()
        scene.geometry.update(geometry)
        graph = kw.get("graph")
        if graph is not None:
            for k in graph:
                if isinstance(k, dict):
                    scene.graph.update(**k)
                elif isinstance(k, (list, tuple)) and len(k) == 3:
                    scene.graph.update(k[1], k[0], **k[2])
            if "base_frame" in kw:
                scene.graph.base_frame = kw["base_frame"]
        else:
            for name in geometry:
                scene.graph.update(frame_from=scene.graph.base_frame, frame_to=name, geometry=name)
        instances = []
        for node in scene.graph.nodes_geometry:
            transform, gname = scene.graph[node]
            if gname in geometry:
                instances.append((np.asarray(transform, np.float64), geometry[gname]))
    except InputError:
        raise
    except IndexError as e:  # the OBJ loader indexes faces into vertices
        raise InputError(f"{src}: face index out of range or inconsistent face data ({e})") from None
    except Exception as e:  # trimesh raises many types on corrupt input
        msg = str(e).splitlines()[0] if str(e) else ""
        raise InputError(f"{src}: unreadable or corrupt {ftype.upper()} file ({e.__class__.__name__}: {msg[:200]})") from None

    parts = []
    for transform, g in instances:
        v = np.asarray(g.vertices, np.float64).reshape(-1, 3)
        f = np.asarray(g.faces, np.int64)
        if f.size == 0:
            continue
        f = f.reshape(len(f), -1)
        vn = g.metadata.get("_warp_sshao_file_normals")
        cn = None
        if vn is not None and vn.shape == v.shape and f.shape[1] == 3 and f.min() >= 0 and f.max() < len(v):
            cn = vn[f]
        if not np.allclose(transform, np.eye(4)) and f.shape[1] == 3:
            v, f, cn = _transform64(v, f, cn, transform, src)
        parts.append(_Part(v, f, cn))
    return parts


def _transform64(v, f, cn, m, src):
    lin = m[:3, :3]
    det = np.linalg.det(lin)
    if not np.isfinite(det) or abs(det) < 1e-300:
        raise InputError(f"{src}: a scene node has a singular transform")
    v = v @ lin.T + m[:3, 3]
    if cn is not None:
        cn = cn @ np.linalg.inv(lin)
    if det < 0:
        f = f[:, ::-1]
        if cn is not None:
            cn = cn[:, ::-1]
    return v, f, cn


def _read_usd(p: Path, src: str) -> list[_Part]:
    try:
        from pxr import Usd, UsdGeom
    except ImportError:
        raise InputError(f"{src}: reading USD files needs the 'usd' extra (usd-core): "
                         f"pip install 'warp-sshao[usd]'") from None
    try:
        with capture_native_stderr() as said:
            stage = Usd.Stage.Open(str(p))
    except Exception as e:
        msg = str(e).replace("\n", " ").strip()
        raise InputError(f"{src}: unreadable or corrupt USD file ({msg[:200]})") from None
    if stage is None:
        raise InputError(f"{src}: unreadable or corrupt USD file" + (f" (USD said: {said.first_line[:200]})"
                                                                     if said.first_line else ""))
    if said.first_line:  # a missing sublayer or reference: the stage would render without it
        why = said.first_line.split(" -- ", 1)[-1]  # drop "Warning: in _ReportErrors at line N of FILE"
        raise InputError(f"{src}: USD could not compose the stage ({why[:200]})")
    time = Usd.TimeCode.EarliestTime()
    # the project's scenes are +Y up (docs/conventions.md): a Z-up stage is turned by -90 degrees about X
    z_up = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
    to_y_up = z_up if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else np.eye(4)
    parts = []
    try:
        for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
            if not prim.IsA(UsdGeom.Mesh):
                continue
            mesh = UsdGeom.Mesh(prim)
            if UsdGeom.Imageable(prim).ComputeVisibility(time) == UsdGeom.Tokens.invisible:
                continue
            pts = mesh.GetPointsAttr().Get(time)
            counts = mesh.GetFaceVertexCountsAttr().Get(time)
            idx = mesh.GetFaceVertexIndicesAttr().Get(time)
            if pts is None or counts is None or idx is None or len(pts) == 0 or len(counts) == 0:
                continue
            pts = np.asarray(pts, np.float64).reshape(-1, 3)
            counts = np.asarray(counts, np.int64)
            idx = np.asarray(idx, np.int64)
            where = f"{src}, prim {prim.GetPath()}"
            if counts.min() < 0 or counts.sum() != len(idx):
                raise InputError(f"{where}: faceVertexCounts sum to {int(counts.sum())} but there are {len(idx)} "
                                 f"faceVertexIndices")
            # fan triangulation in face-vertex ("corner") index space
            starts = np.cumsum(counts) - counts
            ntri = np.maximum(counts - 2, 0)
            poly = np.repeat(np.arange(len(counts)), ntri)
            if len(poly) == 0:
                continue
            k = np.arange(len(poly)) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
            s = starts[poly]
            corners = np.stack([s, s + k, s + k + 1], axis=1)  # (T,3) indices into idx
            faces = idx[corners]
            cn = _usd_normals(mesh, time, len(pts), len(counts), len(idx), corners, faces, poly)
            if mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded:
                faces = faces[:, ::-1]
                if cn is not None:
                    cn = cn[:, ::-1]
            m = to_y_up @ np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), np.float64).T
            if not np.allclose(m, np.eye(4)):
                pts, faces, cn = _transform64(pts, faces, cn, m, where)
            parts.append(_Part(pts, faces, cn))
    except InputError:
        raise
    except Exception as e:
        msg = str(e).replace("\n", " ").strip()
        raise InputError(f"{src}: unreadable or corrupt USD mesh data ({e.__class__.__name__}: {msg[:200]})") from None
    return parts


def _usd_normals(mesh, time, n_pts, n_polys, n_corners, corners, faces, poly):
    from pxr import UsdGeom

    values, interp = None, None
    pv = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("normals")
    if pv and pv.HasAuthoredValue():
        values = pv.ComputeFlattened(time)
        interp = pv.GetInterpolation()
    else:
        attr = mesh.GetNormalsAttr()
        if attr and attr.HasAuthoredValue():
            values = attr.Get(time)
            interp = mesh.GetNormalsInterpolation()
    if values is None or len(values) == 0:
        return None
    n = np.asarray(values, np.float64).reshape(-1, 3)
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(n) == n_pts:
        ok = (faces >= 0) & (faces < n_pts)
        return np.where(ok[..., None], n[np.clip(faces, 0, n_pts - 1)], np.nan)
    if interp == UsdGeom.Tokens.faceVarying and len(n) == n_corners:
        return n[corners]
    if interp == UsdGeom.Tokens.uniform and len(n) == n_polys:
        return np.repeat(n[poly][:, None, :], 3, axis=1)
    if interp == UsdGeom.Tokens.constant and len(n) >= 1:
        return np.broadcast_to(n[0], faces.shape + (3,)).copy()
    return None  # inconsistent normals: ignore and compute crease normals


# --------------------------------------------------------------------------------------------
# procedural shapes (analytic normals; CCW winding seen from outside)
# --------------------------------------------------------------------------------------------
def _vec(x, n=3):
    a = np.asarray(x, np.float64)
    return np.full(n, float(a)) if a.ndim == 0 else a.reshape(n)


def _md(v, f, n, per_vertex: bool = False) -> MeshData:
    """Pack a procedural shape. ``n`` is (F,3,3) per corner, or (V,3) per vertex with
    ``per_vertex``. Triangles are re-oriented so their winding (geometric normal) agrees with the
    analytic shading normals."""
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    if per_vertex:
        n = _unit_rows(np.asarray(n, np.float32))[0]
        nsum = n[f[:, 0]] + n[f[:, 1]] + n[f[:, 2]]
    else:
        n = _unit_rows(np.broadcast_to(np.asarray(n, np.float32), (len(f), 3, 3)))[0]
        nsum = n.sum(axis=1)
    gn, _ = face_normals(v, f)
    flip = np.einsum("ij,ij->i", gn, nsum) < 0
    if flip.any():
        f = f.copy()
        f[flip] = f[flip][:, ::-1]
        if not per_vertex:
            n = n.copy()
            n[flip] = n[flip][:, ::-1]
    cn = n[f] if per_vertex else n
    return MeshData(np.ascontiguousarray(v, np.float32), np.ascontiguousarray(f, np.int32),
                    np.ascontiguousarray(cn, np.float32), 0)


def _grid_faces(rows: int, cols: int, wrap_cols: bool = False) -> np.ndarray:
    """Two triangles per cell of a (rows+1) x (cols+1) vertex grid (or cols columns when wrapped);
    vertex (r, c) is r * ncols_v + c. Winding is fixed up by `_md`."""
    ncv = cols if wrap_cols else cols + 1
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    r, c = r.ravel(), c.ravel()
    c1 = (c + 1) % ncv if wrap_cols else c + 1
    v00, v01 = r * ncv + c, r * ncv + c1
    v10, v11 = (r + 1) * ncv + c, (r + 1) * ncv + c1
    return np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])


def box(center=(0.0, 0.0, 0.0), size=1.0) -> MeshData:
    """Axis-aligned box, 24 vertices (4 per side), 12 triangles, flat normals."""
    c, h = _vec(center), 0.5 * _vec(size)
    verts, faces, norms = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            a = np.zeros(3)
            a[(axis + 1) % 3] = 1.0
            b = np.cross(n, a)  # a x b = n
            quad = np.array([-a - b, a - b, a + b, -a + b]) + n
            base = len(verts) * 4
            verts.append(c + quad * h)
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
            norms += [[n, n, n]] * 2
    return _md(np.concatenate(verts), faces, norms)


def plane(center=(0.0, 0.0, 0.0), size=1.0, subdivisions: int = 1) -> MeshData:
    """Square (or ``size=(sx, sz)`` rectangular) plane in XZ facing +Y, ``subdivisions`` cells a side."""
    c = _vec(center)
    s = _vec(size, 2)
    n = max(1, int(subdivisions))
    t = np.linspace(-0.5, 0.5, n + 1)
    zz, xx = np.meshgrid(t * s[1], t * s[0], indexing="ij")  # rows along z, cols along x
    v = np.stack([xx.ravel(), np.zeros(xx.size), zz.ravel()], 1) + c
    f = _grid_faces(n, n)
    normals = np.broadcast_to([0.0, 1.0, 0.0], (len(f), 3, 3))
    return _md(v, f, normals)


def uv_sphere(center=(0.0, 0.0, 0.0), radius: float = 0.5, n_lat: int = 16, n_lon: int = 32) -> MeshData:
    """Latitude/longitude sphere with single-vertex poles and radial normals."""
    c = _vec(center)
    n_lat, n_lon = max(2, int(n_lat)), max(3, int(n_lon))
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]          # interior rings, from +Y down
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1).reshape(-1, 3)
    dirs = np.concatenate([[[0.0, 1.0, 0.0]], d, [[0.0, -1.0, 0.0]]])
    nr = n_lat - 1  # rings
    ring = lambda r, k: 1 + r * n_lon + (k % n_lon)  # noqa: E731
    k = np.arange(n_lon)
    top = np.stack([np.zeros(n_lon, int), ring(0, k), ring(0, k + 1)], 1)
    south = len(dirs) - 1
    bottom = np.stack([np.full(n_lon, south), ring(nr - 1, k + 1), ring(nr - 1, k)], 1)
    mid = _grid_faces(nr - 1, n_lon, wrap_cols=True) + 1 if nr > 1 else np.zeros((0, 3), int)
    f = np.concatenate([top, mid, bottom])
    return _md(c + radius * dirs, f, dirs, per_vertex=True)


def cylinder(center=(0.0, 0.0, 0.0), radius: float = 0.5, height: float = 1.0, segments: int = 32) -> MeshData:
    """Capped cylinder along Y, centred at ``center``; smooth sides, flat caps."""
    c = _vec(center)
    m = max(3, int(segments))
    phi = np.linspace(0.0, 2 * np.pi, m, endpoint=False)
    ring = np.stack([np.sin(phi), np.zeros(m), np.cos(phi)], 1)
    h = 0.5 * height
    side_v = np.concatenate([ring * radius + [0, -h, 0], ring * radius + [0, h, 0]])
    k = np.arange(m)
    k1 = (k + 1) % m
    side_f = np.concatenate([np.stack([k, k1, m + k1], 1), np.stack([k, m + k1, m + k], 1)])
    side_n = np.concatenate([ring, ring])[side_f]
    top_v = np.concatenate([[[0, h, 0]], ring * radius + [0, h, 0]])
    top_f = np.stack([np.zeros(m, int), 1 + k, 1 + k1], 1)
    bot_v = np.concatenate([[[0, -h, 0]], ring * radius + [0, -h, 0]])
    bot_f = np.stack([np.zeros(m, int), 1 + k1, 1 + k], 1)
    v = np.concatenate([side_v, top_v, bot_v]) + c
    f = np.concatenate([side_f, top_f + 2 * m, bot_f + 3 * m + 1])
    n = np.concatenate([side_n, np.broadcast_to([0.0, 1.0, 0.0], (m, 3, 3)), np.broadcast_to([0.0, -1.0, 0.0], (m, 3, 3))])
    return _md(v, f, n)


def torus(center=(0.0, 0.0, 0.0), radius: float = 0.5, minor_radius: float = 0.15,
          n_major: int = 48, n_minor: int = 24) -> MeshData:
    """Torus lying in the XZ plane (axis +Y) with analytic normals."""
    c = _vec(center)
    a, b = max(3, int(n_major)), max(3, int(n_minor))
    u = np.linspace(0.0, 2 * np.pi, a, endpoint=False)
    w = np.linspace(0.0, 2 * np.pi, b, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")  # rows: major angle, cols: minor angle
    radial = np.stack([np.sin(uu), np.zeros_like(uu), np.cos(uu)], -1)
    n = radial * np.cos(ww)[..., None] + np.array([0.0, 1.0, 0.0]) * np.sin(ww)[..., None]
    v = radial * radius + n * minor_radius
    n, v = n.reshape(-1, 3), v.reshape(-1, 3)
    # grid wrapped in both directions
    r, k = np.meshgrid(np.arange(a), np.arange(b), indexing="ij")
    r, k = r.ravel(), k.ravel()
    r1, k1 = (r + 1) % a, (k + 1) % b
    v00, v01, v10, v11 = r * b + k, r * b + k1, r1 * b + k, r1 * b + k1
    f = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return _md(v + c, f, n, per_vertex=True)


def heightfield(center=(0.0, 0.0, 0.0), size=1.0, subdivisions: int = 64,
                amplitude: float = 0.1, wavelength: float = 1.0) -> MeshData:
    """Wavy terrain y = A sin(kx) cos(kz) (+ a second octave) over an XZ square, analytic normals."""
    c = _vec(center)
    s = _vec(size, 2)
    n = max(1, int(subdivisions))
    t = np.linspace(-0.5, 0.5, n + 1)
    zz, xx = np.meshgrid(t * s[1], t * s[0], indexing="ij")
    k = 2 * np.pi / wavelength
    y = amplitude * (np.sin(k * xx) * np.cos(k * zz) + 0.3 * np.sin(2.7 * k * xx + 1.0) * np.sin(2.3 * k * zz))
    dydx = amplitude * (k * np.cos(k * xx) * np.cos(k * zz) + 0.3 * 2.7 * k * np.cos(2.7 * k * xx + 1.0) * np.sin(2.3 * k * zz))
    dydz = amplitude * (-k * np.sin(k * xx) * np.sin(k * zz) + 0.3 * 2.3 * k * np.sin(2.7 * k * xx + 1.0) * np.cos(2.3 * k * zz))
    v = np.stack([xx.ravel(), y.ravel(), zz.ravel()], 1) + c
    nrm = np.stack([-dydx.ravel(), np.ones(xx.size), -dydz.ravel()], 1)
    f = _grid_faces(n, n)
    return _md(v, f, nrm, per_vertex=True)


def concatenate(meshes: list[MeshData]) -> MeshData:
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
    src_offs = np.cumsum([0] + [m.n_source_faces for m in meshes])[:-1]
    skipped = any(m.source_faces is not None for m in meshes)
    return MeshData(np.concatenate([m.vertices for m in meshes]).astype(np.float32),
                    np.concatenate([m.faces + o for m, o in zip(meshes, offs)]).astype(np.int32),
                    np.concatenate([m.corner_normals for m in meshes]).astype(np.float32),
                    int(sum(m.n_degenerate_skipped for m in meshes)),
                    np.concatenate([m.source_face_index() + o for m, o in zip(meshes, src_offs)]).astype(np.int32)
                    if skipped else None)
