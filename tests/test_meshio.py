"""Mesh loading, validation, crease normals and procedural shapes (warp_sshao.scene.meshio)."""
import math
import time

import numpy as np
import pytest
import trimesh

from warp_sshao.errors import InputError
from warp_sshao.scene import meshio


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def _radial(md):
    return md.vertices[md.faces].astype(np.float64)


def _check_meshdata(md):
    assert md.vertices.dtype == np.float32 and md.vertices.ndim == 2 and md.vertices.shape[1] == 3
    assert md.faces.dtype == np.int32 and md.faces.shape[1] == 3
    assert md.corner_normals.dtype == np.float32 and md.corner_normals.shape == (len(md.faces), 3, 3)
    assert np.allclose(np.linalg.norm(md.corner_normals, axis=-1), 1.0, atol=1e-5)
    assert md.faces.min() >= 0 and md.faces.max() < len(md.vertices)


def _expect_error(path, *fragments):
    with pytest.raises(InputError) as ei:
        meshio.load_mesh(path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(path) in msg
    for f in fragments:
        assert f in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "off", "glb"])
def test_load_formats_sphere(tmp_path, ext):
    ico = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    path = tmp_path / f"sphere.{ext}"
    ico.export(path)
    md = meshio.load_mesh(path)
    _check_meshdata(md)
    assert md.n_triangles == len(ico.faces)
    assert md.n_degenerate_skipped == 0
    # smooth shading (no file normals -> crease normals on the welded mesh; STL has unshared vertices)
    assert _angle_deg(md.corner_normals, _radial(md)).max() < 2.0


def test_file_normals_are_used_ply_obj(tmp_path):
    box = trimesh.creation.box()
    weird = np.tile([0.0, 1.0, 0.0], (len(box.vertices), 1))
    mesh = trimesh.Trimesh(box.vertices, box.faces, vertex_normals=weird, process=False)
    for ext in ("ply", "obj"):
        path = tmp_path / f"n.{ext}"
        mesh.export(path, include_normals=True) if ext == "obj" else mesh.export(path)
        md = meshio.load_mesh(path)
        assert np.allclose(md.corner_normals, [0.0, 1.0, 0.0]), ext
        # an explicit crease angle overrides the file's normals: flat box
        md = meshio.load_mesh(path, crease_deg=30.0)
        gn, _ = meshio.face_normals(md.vertices, md.faces)
        assert np.allclose(md.corner_normals, gn[:, None, :], atol=1e-5), ext


def test_ply_without_normals_gets_crease_normals(tmp_path):
    box = trimesh.creation.box()
    path = tmp_path / "b.ply"
    trimesh.Trimesh(box.vertices, box.faces, process=False).export(path)
    assert b"nx" not in path.read_bytes()[:400]
    md = meshio.load_mesh(path)
    gn, _ = meshio.face_normals(md.vertices, md.faces)
    assert np.allclose(md.corner_normals, gn[:, None, :], atol=1e-5)


def test_glb_scene_transforms_applied(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(), transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    rot = trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1])
    rot[:3, 3] = [-5, 0, 0]
    scene.add_geometry(trimesh.creation.box(extents=[2, 1, 1]), transform=rot)
    path = tmp_path / "s.glb"
    scene.export(path)
    md = meshio.load_mesh(path)
    _check_meshdata(md)
    assert md.n_triangles == 24
    lo, hi = md.bounds()
    assert np.allclose(lo, [-5.5, -1.0, -0.5], atol=1e-5) and np.allclose(hi, [5.5, 1.0, 0.5], atol=1e-5)
    # shading normals agree with the (transformed) geometry: outward and flat
    gn, _ = meshio.face_normals(md.vertices, md.faces)
    assert np.allclose(md.corner_normals, gn[:, None, :], atol=1e-4)


USDA = """#usda 1.0
(
    upAxis = "Y"
)
def Xform "root"
{
    double3 xformOp:translate = (10, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
    def Mesh "quad"
    {
        int[] faceVertexCounts = [4, 3]
        int[] faceVertexIndices = [0, 1, 2, 3, 0, 2, 4]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, -1)]
        %s
    }
}
"""


def test_usd_fan_triangulation_transform_and_normals(tmp_path):
    pytest.importorskip("pxr")
    path = tmp_path / "q.usda"
    path.write_text(USDA % "")
    md = meshio.load_mesh(path)
    _check_meshdata(md)
    assert md.n_triangles == 3  # quad -> 2, triangle -> 1
    assert np.allclose(md.bounds()[0], [10, 0, -1]) and np.allclose(md.bounds()[1], [11, 1, 0])
    # with authored faceVarying normals, those are used
    normals = "normal3f[] normals = [" + ", ".join(["(0, 0, 1)"] * 7) + '] (\n interpolation = "faceVarying"\n )'
    path.write_text(USDA % normals)
    md = meshio.load_mesh(path)
    assert np.allclose(md.corner_normals, [0, 0, 1])


def test_warp_bunny_usd():
    pytest.importorskip("pxr")
    import os

    import warp

    path = os.path.join(os.path.dirname(warp.__file__), "examples", "assets", "bunny.usd")
    md = meshio.load_mesh(path)
    _check_meshdata(md)
    assert md.n_triangles > 10000


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def test_missing_file(tmp_path):
    _expect_error(tmp_path / "nope.ply", "does not exist")


def test_unsupported_extension(tmp_path):
    p = tmp_path / "m.xyz"
    p.write_text("1 2 3\n")
    _expect_error(p, "unsupported", ".ply", ".usd")


def test_nan_vertices(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    _expect_error(p, "finite")


def test_infinite_vertices_ply(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]], float)
    p = tmp_path / "inf.ply"
    trimesh.Trimesh(v, [[0, 1, 2]], process=False).export(p)
    _expect_error(p, "finite")


def test_out_of_range_indices(tmp_path):
    p = tmp_path / "oor.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n")
    _expect_error(p, "out of range")
    p = tmp_path / "oor.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    _expect_error(p, "out of range")


def test_corrupt_files(tmp_path):
    p = tmp_path / "bad.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nend_header\n\x00\x01")
    _expect_error(p, "corrupt")
    p = tmp_path / "bad.glb"
    p.write_bytes(b"glTF" + bytes(range(100)))
    _expect_error(p, "corrupt")
    p = tmp_path / "bad.off"
    p.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")
    _expect_error(p)


def test_corrupt_usd(tmp_path):
    pytest.importorskip("pxr")
    p = tmp_path / "bad.usda"
    p.write_text("#usda 1.0\n( garbage")
    _expect_error(p, "corrupt")


def test_empty_and_no_triangles(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("")
    _expect_error(p, "empty")
    p = tmp_path / "points.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    _expect_error(p, "no triangles")
    p = tmp_path / "flat.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    _expect_error(p, "degenerate")


def test_degenerate_triangles_removed_and_counted(tmp_path):
    p = tmp_path / "deg.obj"
    # real, collinear (zero area), repeated index, coincident positions
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 0 0 0\n"
                 "f 1 2 3\nf 1 2 4\nf 1 1 3\nf 1 5 2\n")
    md = meshio.load_mesh(p)
    assert md.n_triangles == 1 and md.n_degenerate_skipped == 3
    assert sorted(md.faces[0].tolist()) == [0, 1, 2]


# ---------------------------------------------------------------------------------------------
# crease normals
# ---------------------------------------------------------------------------------------------
def _crease_twin(vertices, faces, crease_deg):
    """Slow, obvious reference: per corner, loop over the faces around its vertex."""
    v = np.asarray(vertices, np.float64)
    fn, area2 = meshio.face_normals(v, faces)
    ang = meshio.corner_angles(v, faces)
    around = {}
    for fi, tri in enumerate(faces):
        for c, vi in enumerate(tri):
            around.setdefault(int(vi), []).append((fi, c))
    cos_t = math.cos(math.radians(crease_deg))
    out = np.zeros((len(faces), 3, 3))
    for fi, tri in enumerate(faces):
        for c, vi in enumerate(tri):
            s = np.zeros(3)
            for g, cg in around[int(vi)]:
                if area2[fi] == 0 or fn[fi] @ fn[g] >= cos_t:
                    s += ang[g, cg] * fn[g]
            n = np.linalg.norm(s)
            out[fi, c] = s / n if n > 0 else fn[fi]
    return out


def _random_mesh(seed=0):
    rng = np.random.default_rng(seed)
    ico = trimesh.creation.icosphere(subdivisions=2)
    v = ico.vertices * (1.0 + 0.25 * rng.standard_normal((len(ico.vertices), 1)))
    return v, np.asarray(ico.faces)


@pytest.mark.parametrize("crease_deg", [20.0, 45.0, 90.0])
def test_crease_matches_python_twin(crease_deg):
    v, f = _random_mesh()
    fast = meshio.crease_normals(v, f, crease_deg)
    slow = _crease_twin(v, f, crease_deg)
    assert fast.shape == (len(f), 3, 3) and fast.dtype == np.float32
    assert _angle_deg(fast, slow).max() < 0.05


def test_crease_high_degree_path_matches_twin(monkeypatch):
    v, f = _random_mesh(1)
    monkeypatch.setattr(meshio, "_BIG_DEGREE", 3)  # every vertex takes the grouped dense path
    fast = meshio.crease_normals(v, f, 30.0)
    assert _angle_deg(fast, _crease_twin(v, f, 30.0)).max() < 0.05


def test_crease_box_flat_and_sphere_smooth():
    box = trimesh.creation.box(extents=[1, 2, 3])
    cn = meshio.crease_normals(box.vertices, box.faces, 30.0)
    gn, _ = meshio.face_normals(box.vertices, box.faces)
    assert np.allclose(cn, gn[:, None, :], atol=1e-6)
    ico = trimesh.creation.icosphere(subdivisions=4)
    cn = meshio.crease_normals(ico.vertices, ico.faces, 30.0)
    assert _angle_deg(cn, ico.vertices[ico.faces]).max() < 2.0


def test_crease_fan_high_degree_fast():
    n = 20000  # a fan-triangulated 20000-gon: one vertex of degree 20000
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.concatenate([[[0, 0, 0]], np.stack([np.cos(a), np.zeros(n), np.sin(a)], 1)])
    f = np.stack([np.zeros(n, int), 1 + (np.arange(n) + 1) % n, 1 + np.arange(n)], 1)
    t = time.perf_counter()
    cn = meshio.crease_normals(v, f)
    assert time.perf_counter() - t < 5.0
    assert np.allclose(np.abs(cn[..., 1]), 1.0, atol=1e-5)


def test_crease_speed_300k():
    hf = meshio.heightfield((0, 0, 0), 10.0, 400, amplitude=0.2, wavelength=2.0)  # 320k triangles
    t = time.perf_counter()
    cn = meshio.crease_normals(hf.vertices, hf.faces)
    assert time.perf_counter() - t < 5.0
    assert np.percentile(_angle_deg(cn, hf.corner_normals), 99) < 2.0


# ---------------------------------------------------------------------------------------------
# procedural shapes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("make", [
    lambda: meshio.box((1, 2, 3), (1, 2, 3)),
    lambda: meshio.plane((0, 1, 0), (2, 3), 4),
    lambda: meshio.uv_sphere((0, 0.5, 0), 0.5, 12, 24),
    lambda: meshio.cylinder((0, 0, 0), 0.3, 1.0, 24),
    lambda: meshio.torus((0, 0, 0), 0.5, 0.15, 32, 16),
    lambda: meshio.heightfield((0, 0, 0), 4.0, 64, 0.1, 1.0),
])
def test_procedural_shapes(make):
    md = make()
    _check_meshdata(md)
    gn, area2 = meshio.face_normals(md.vertices, md.faces)
    assert (area2 > 0).all()
    # winding agrees with the analytic shading normals
    assert (np.einsum("fj,fcj->fc", gn, md.corner_normals) > 0).all()


def test_procedural_geometry():
    s = meshio.uv_sphere((1, 2, 3), 0.5, 16, 32)
    assert np.allclose(np.linalg.norm(s.vertices - [1, 2, 3], axis=1), 0.5, atol=1e-6)
    assert _angle_deg(s.corner_normals, s.vertices[s.faces] - np.array([1, 2, 3])).max() < 0.05  # float32 positions
    lo, hi = meshio.box((1, 2, 3), (1, 2, 3)).bounds()
    assert np.allclose(lo, [0.5, 1, 1.5]) and np.allclose(hi, [1.5, 3, 4.5])
    p = meshio.plane((0, 0, 0), 2.0, 3)
    assert p.n_triangles == 18 and np.allclose(p.corner_normals, [0, 1, 0])
    # mirroring transform keeps winding and normals consistent
    m = np.diag([-1.0, 1.0, 1.0, 1.0])
    t = meshio.box().transformed(m)
    gn, _ = meshio.face_normals(t.vertices, t.faces)
    assert np.allclose(t.corner_normals, gn[:, None, :], atol=1e-6)


def test_usd_z_up_stage_is_turned_to_y_up(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from warp_sshao.scene.meshio import load_mesh

    def write(path, up):
        stage = Usd.Stage.CreateNew(str(path))
        UsdGeom.SetStageUpAxis(stage, up)
        m = UsdGeom.Mesh.Define(stage, "/tri")
        m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 0, 2)])  # 2 units along the stage's up when Z-up
        m.CreateFaceVertexCountsAttr([3])
        m.CreateFaceVertexIndicesAttr([0, 1, 2])
        stage.GetRootLayer().Save()

    write(tmp_path / "z.usda", UsdGeom.Tokens.z)
    write(tmp_path / "y.usda", UsdGeom.Tokens.y)
    vz = load_mesh(tmp_path / "z.usda").vertices
    vy = load_mesh(tmp_path / "y.usda").vertices
    assert np.allclose(vz.max(axis=0), [1, 2, 0]) and np.allclose(vz.min(axis=0), [0, 0, 0])  # Z-up's z became +Y
    assert np.allclose(vy.max(axis=0), [1, 0, 2])
