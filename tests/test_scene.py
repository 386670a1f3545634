"""Scenes: built-ins, strict TOML scene files, mesh-file scenes, flatten and animation."""
import math

import numpy as np
import pytest
import trimesh

from warp_sshao.errors import InputError
from warp_sshao.scene import meshio
from warp_sshao.scene.camera import Camera
from warp_sshao.scene.files import DEFAULT_LIGHTING, Animation, Mesh, Scene, list_scenes, load_scene
from warp_sshao.scene.lights import DistantLight, Lighting

BUILTINS = ["figure1", "corner", "spheres", "bunny", "stress", "dynamic", "thin", "stairs", "terrain", "bleed"]


def _toml_error(tmp_path, text, *fragments, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        load_scene(str(p))
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(p) in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


BOX = '[[mesh]]\nshape = "box"\n'


def _ray_hits(o, d, tri):
    """Möller-Trumbore: distances (N,) of rays o + t d (o (3,) or (N,3), d (N,3)) to the nearest
    of triangles tri (F,3,3); inf for misses, and the hit triangle index."""
    o = np.broadcast_to(np.asarray(o, np.float64), np.shape(d))
    best = np.full(len(d), np.inf)
    idx = np.full(len(d), -1)
    for s in range(0, len(tri), 4096):
        t3 = tri[s:s + 4096].astype(np.float64)
        e1, e2 = t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0]
        p = np.cross(d[:, None, :], e2[None])
        det = np.einsum("fj,rfj->rf", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o[:, None, :] - t3[None, :, 0]
        u = np.einsum("rfj,rfj->rf", tv, p) * inv
        q = np.cross(tv, e1[None])
        v = np.einsum("rj,rfj->rf", d, q) * inv
        t = np.einsum("fj,rfj->rf", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
        t = np.where(hit, t, np.inf)
        k = np.argmin(t, axis=1)
        tk = t[np.arange(len(d)), k]
        better = tk < best
        best[better] = tk[better]
        idx[better] = k[better] + s
    return best, idx


# ---------------------------------------------------------------------------------------------
# built-ins
# ---------------------------------------------------------------------------------------------
def test_list_scenes():
    scenes = list_scenes()
    names = [n for n, _ in scenes]
    assert names == BUILTINS
    assert all(isinstance(d, str) and d and "\n" not in d for _, d in scenes)


@pytest.mark.parametrize("name", [n for n in BUILTINS if n != "stress"])
def test_builtin_scene_loads(name):
    if name == "bunny":
        pytest.importorskip("pxr")
    s = load_scene(name)
    assert s.name == name and s.source == name
    assert isinstance(s.lighting, Lighting) and isinstance(s.camera, Camera)
    assert (s.camera.width, s.camera.height) == (320, 240)
    v, f, n, a = s.flatten()
    assert v.dtype == np.float32 and f.dtype == np.int32 and n.dtype == np.float32 and a.dtype == np.float32
    assert v.shape[1] == 3 and f.shape == (s.n_triangles, 3) and n.shape == (s.n_triangles, 3, 3)
    assert a.shape == (s.n_triangles, 3) and f.min() >= 0 and f.max() < len(v)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    lo, hi = s.bounds()
    assert lo[1] > -1e-3  # +Y up, nothing below the ground
    # the camera sees the scene: the ray through the image centre hits geometry
    cam = s.camera
    d = cam.view_rotation().T @ cam.pixel_rays()[cam.height // 2, cam.width // 2]
    t, _ = _ray_hits(np.array(cam.eye), d[None] / np.linalg.norm(d), v[f])
    assert np.isfinite(t[0])


def test_stress_scene():
    s = load_scene("stress")
    assert s.n_triangles >= 1_000_000
    v, f, n, a = s.flatten()
    assert f.shape == (s.n_triangles, 3) and n.shape == (s.n_triangles, 3, 3)


def test_figure1_layout():
    s = load_scene("figure1")
    assert len(s.lighting.lights) == 2
    blue, yellow = sorted(s.lighting.lights, key=lambda l: -l.color[2])
    assert blue.color[2] > 2 * blue.color[0] and yellow.color[0] > 2 * yellow.color[2]
    assert blue.direction[0] < 0 < yellow.direction[0]  # left vs right
    assert max(s.lighting.sky) < 0.05
    ground = next(m for m in s.meshes if m.name == "ground")
    glo, ghi = ground.vertices.min(0), ground.vertices.max(0)
    assert ghi[0] - glo[0] >= 20 - 1e-4 and ghi[2] > s.camera.eye[2] + 3  # extends well behind the camera

    # pixel (160, 200) shows geometry, and it is visibly occluded (ray-traced AO within R = 0.5)
    v, f, _, _ = s.flatten()
    tri = v[f]
    cam = s.camera
    d = cam.view_rotation().T @ cam.pixel_rays()[200, 160]
    d /= np.linalg.norm(d)
    t, k = _ray_hits(np.array(cam.eye), d[None], tri)
    assert np.isfinite(t[0])
    p = np.array(cam.eye) + t[0] * d
    gn, _ = meshio.face_normals(v, f)
    nrm = gn[k[0]] * (-1 if gn[k[0]] @ d > 0 else 1)
    rng = np.random.default_rng(0)
    u1, u2 = rng.random(192), rng.random(192)
    r, ph = np.sqrt(u1), 2 * np.pi * u2
    a = np.cross(nrm, [1.0, 0, 0] if abs(nrm[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(nrm, a)
    dirs = (r * np.cos(ph))[:, None] * a + (r * np.sin(ph))[:, None] * b + np.sqrt(1 - u1)[:, None] * nrm
    near = np.linalg.norm(tri.mean(axis=1) - p, axis=1) < 1.0  # only triangles that can be within R
    th, _ = _ray_hits(p + 1e-4 * nrm, dirs, tri[near])
    ao = 1.0 - np.mean(th < 0.5)
    assert ao < 0.8


def test_corner_geometry():
    s = load_scene("corner")
    normals = {m.name: m.corner_normals.reshape(-1, 3).mean(0) for m in s.meshes}
    assert np.allclose(normals["floor"], [0, 1, 0]) and np.allclose(normals["wall_x0"], [1, 0, 0])
    assert np.allclose(normals["wall_z0"], [0, 0, 1])
    lo, hi = s.bounds()
    assert np.allclose(lo, 0, atol=1e-6) and np.allclose(hi, 2, atol=1e-6)


def test_width_height_override_and_unknown_scene():
    s = load_scene("corner", width=64, height=32)
    assert (s.camera.width, s.camera.height) == (64, 32)
    with pytest.raises(InputError) as ei:
        load_scene("no_such_scene")
    assert "figure1" in str(ei.value) and "stress" in str(ei.value)


# ---------------------------------------------------------------------------------------------
# mesh files as scenes
# ---------------------------------------------------------------------------------------------
def test_mesh_file_scene(tmp_path):
    p = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=2.0).export(p)
    s = load_scene(str(p))
    assert [m.name for m in s.meshes] == ["ball", "ground"] and s.lighting == DEFAULT_LIGHTING
    assert np.allclose(s.meshes[0].albedo, 0.8)
    assert s.source == str(p)
    lo, hi = s.meshes[0].vertices.min(axis=0), s.meshes[0].vertices.max(axis=0)
    assert np.isclose(s.meshes[1].vertices[:, 1], lo[1]).all()  # the ground touches the ball's lowest point
    assert np.isclose(s.settings["radius"], 0.1 * np.linalg.norm(hi - lo))  # R from the ball, not the ground
    # framed: every vertex projects inside the image, and the ball fills most of it
    cam = s.camera
    vc = np.c_[s.meshes[0].vertices, np.ones(len(s.meshes[0].vertices))] @ cam.view_matrix().T
    x = vc[:, 0] / -vc[:, 2] / (cam.tan_half_fov * cam.aspect)
    y = vc[:, 1] / -vc[:, 2] / cam.tan_half_fov
    assert (vc[:, 2] < 0).all() and np.abs(x).max() < 1 and np.abs(y).max() < 1
    assert np.abs(y).max() > 0.7
    bare = load_scene(str(p), ground=False)
    assert len(bare.meshes) == 1 and bare.settings == {} and bare.camera.eye == cam.eye


def test_mesh_file_scene_errors(tmp_path):
    p = tmp_path / "bad.stl"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="bad.stl"):
        load_scene(str(p))
    q = tmp_path / "notes.txt"
    q.write_text("hi")
    with pytest.raises(InputError, match="unsupported"):
        load_scene(str(q))


# ---------------------------------------------------------------------------------------------
# TOML scene files
# ---------------------------------------------------------------------------------------------
def test_toml_minimal_and_defaults(tmp_path):
    p = tmp_path / "mini.toml"
    p.write_text(BOX)
    s = load_scene(str(p))
    assert s.name == "mini" and s.n_triangles == 12 and s.lighting == DEFAULT_LIGHTING
    assert s.settings == {} and s.camera.width == 320


def test_toml_full(tmp_path):
    (tmp_path / "sub").mkdir()
    trimesh.creation.box().export(tmp_path / "sub" / "cube.ply")
    p = tmp_path / "full.toml"
    p.write_text("""
name = "full"
description = "everything"
[camera]
eye = [0, 1, 5]
target = [0, 0, 0]
fov_y_deg = 40
width = 100
height = 50
[render]
method = "sshao"
samples = 8
radius = inf
range_check = false
[[mesh]]
file = "sub/cube.ply"
translate = [0, 0.5, 0]
scale = 2
albedo = [0.2, 0.4, 0.6]
[[mesh]]
shape = "sphere"
radius = 0.25
segments = 8
translate = [2, 0.25, 0]
[mesh.animation]
velocity = [1, 0, 0]
[[mesh]]
shape = "torus"
radius = 0.5
minor_radius = 0.1
[[mesh]]
shape = "cylinder"
height = 2
[[mesh]]
shape = "plane"
size = [4, 2]
subdivisions = 2
[[light]]
direction = [0, 1, 0]
color = [1, 0.5, 0.25]
angular_radius_deg = 10
[sky]
color = [0.1, 0.1, 0.1]
""")
    s = load_scene(str(p))
    assert s.name == "full" and s.description == "everything"
    assert (s.camera.width, s.camera.height) == (100, 50) and s.camera.up == (0.0, 1.0, 0.0)
    assert s.settings == {"method": "sshao", "samples": 8, "radius": math.inf, "range_check": False}
    cube = s.meshes[0]
    assert cube.name == "cube0"
    assert np.allclose(cube.vertices.min(0), [-1, -0.5, -1]) and np.allclose(cube.vertices.max(0), [1, 1.5, 1])
    assert np.allclose(cube.albedo, [0.2, 0.4, 0.6])
    assert s.meshes[1].animation == Animation("translate", velocity=(1.0, 0.0, 0.0))
    assert s.lighting.lights[0] == DistantLight((0, 1, 0), (1, 0.5, 0.25), 10)
    assert s.lighting.sky == (0.1, 0.1, 0.1)
    plane = s.meshes[4]
    assert np.allclose(plane.vertices.max(0) - plane.vertices.min(0), [4, 0, 2])


def test_toml_rotate_then_translate(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text('[[mesh]]\nshape = "box"\nsize = [2, 0.2, 0.2]\nrotate_deg = [0, 0, 90]\ntranslate = [5, 0, 0]\n')
    s = load_scene(str(p))
    lo, hi = s.bounds()
    assert np.allclose(lo, [4.9, -1, -0.1], atol=1e-6) and np.allclose(hi, [5.1, 1, 0.1], atol=1e-6)
    gn, _ = meshio.face_normals(s.meshes[0].vertices, s.meshes[0].faces)
    assert np.allclose(s.meshes[0].corner_normals, gn[:, None], atol=1e-5)


def test_toml_relative_paths_resolve_against_file_dir(tmp_path, monkeypatch):
    d = tmp_path / "scenes"
    d.mkdir()
    trimesh.creation.box().export(d / "m.obj")
    (d / "s.toml").write_text('[[mesh]]\nfile = "m.obj"\n')
    monkeypatch.chdir(tmp_path)  # cwd differs from the scene's directory
    s = load_scene("scenes/s.toml")
    assert s.n_triangles == 12


@pytest.mark.parametrize("text, key", [
    ('nmae = "x"\n' + BOX, "'nmae'"),
    ('[camera]\neye = [0, 1, 3]\ntarget = [0, 0, 0]\nfov = 40\n' + BOX, "camera.fov"),
    ('[render]\nsampels = 4\n' + BOX, "render.sampels"),
    (BOX + '[[mesh]]\nshape = "box"\n[[mesh]]\nshape = "sphere"\nalbdo = [1, 1, 1]\n', "mesh[2].albdo"),
    (BOX + '[mesh.animation]\nvelocty = [1, 0, 0]\n', "mesh[0].animation.velocty"),
    (BOX + '[[light]]\ndirection = [0, 1, 0]\ncolour = [1, 1, 1]\n', "light[0].colour"),
    (BOX + '[sky]\nradiance = [1, 1, 1]\n', "sky.radiance"),
    (BOX + '[environment]\npath = "x.exr"\n', "environment.path"),
])
def test_toml_unknown_keys(tmp_path, text, key):
    msg = _toml_error(tmp_path, text, key)
    assert "unknown key" in msg


@pytest.mark.parametrize("text, key, expected", [
    ('[[mesh]]\nshape = "box"\nalbedo = "red"\n', "mesh[0].albedo", "list of 3 numbers"),
    ('[[mesh]]\nshape = "box"\nalbedo = [1, 2, 0]\n', "mesh[0].albedo", "[0, 1]"),
    ('[[mesh]]\nshape = "box"\ntranslate = [1, 2]\n', "mesh[0].translate", "list of 3 numbers"),
    ('[[mesh]]\nshape = "sphere"\nradius = "big"\n', "mesh[0].radius", "number"),
    ('[[mesh]]\nshape = "sphere"\nsegments = 2.5\n', "mesh[0].segments", "whole number"),
    ('[[mesh]]\nshape = "box"\nradius = 1\n', "mesh[0].radius", "does not apply to shape 'box'"),
    ('[[mesh]]\nshape = "cone"\n', "mesh[0].shape", "box, plane, sphere"),
    ('[[mesh]]\nshape = "box"\nfile = "a.ply"\n', "mesh[0]", "exactly one of"),
    ('[[mesh]]\nname = "x"\n', "mesh[0]", "exactly one of"),
    ('[[mesh]]\nshape = "box"\nscale = 0\n', "mesh[0].scale", "non-zero"),
    ('[render]\nsamples = [1, 2]\n' + BOX, "render.samples", "number, string or boolean"),
    ('name = 3\n' + BOX, "name", "string"),
    ('mesh = 3\n', "mesh", "array of tables"),
    ('[mesh]\nshape = "box"\n', "mesh", "array of tables"),
    ('camera = 3\n' + BOX, "camera", "table"),
    ('[camera]\neye = "here"\ntarget = [0, 0, 0]\nfov_y_deg = 40\n' + BOX, "eye", "3 numbers"),
    ('[camera]\ntarget = [0, 0, 0]\nfov_y_deg = 40\n' + BOX, "eye", "missing"),
    (BOX + '[[light]]\ncolor = [1, 1, 1]\n', "light[0].direction", "required"),
    (BOX + '[[light]]\ndirection = [0, 1, 0]\nangular_radius_deg = 0\n', "light[0].angular_radius_deg", "[0.01, 90]"),
    (BOX + '[mesh.animation]\ndegrees_per_second = 10\nvelocity = [1, 0, 0]\n', "mesh[0].animation", "give one"),
    (BOX + '[mesh.animation]\nrotate_axis = [0, 1, 0]\n', "mesh[0].animation.degrees_per_second", "required"),
    ('', "mesh", "no [[mesh]]"),
])
def test_toml_wrong_types_and_values(tmp_path, text, key, expected):
    _toml_error(tmp_path, text, key, expected)


def test_toml_syntax_error(tmp_path):
    _toml_error(tmp_path, "[[mesh]\nshape = box\n", "not valid TOML")


def test_toml_missing_referenced_files(tmp_path):
    msg = _toml_error(tmp_path, '[[mesh]]\nfile = "nowhere/m.ply"\n', "mesh[0].file", "does not exist")
    assert str(tmp_path / "nowhere" / "m.ply") in msg
    msg = _toml_error(tmp_path, BOX + '[environment]\nfile = "sky.exr"\n', "environment.file", "does not exist")
    assert str(tmp_path / "sky.exr") in msg


def test_toml_bad_referenced_mesh_names_both(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    msg = _toml_error(tmp_path, '[[mesh]]\nfile = "m.obj"\n', "mesh[0].file", "finite")
    assert str(tmp_path / "m.obj") in msg


def test_missing_toml_file(tmp_path):
    with pytest.raises(InputError, match="figure1"):
        load_scene(str(tmp_path / "none.toml"))


# ---------------------------------------------------------------------------------------------
# Mesh, Scene, Animation
# ---------------------------------------------------------------------------------------------
def _scene_with(meshes):
    cam = Camera(eye=(0, 1, 5), target=(0, 0, 0))
    return Scene("t", meshes, DEFAULT_LIGHTING, cam, {}, "test")


def test_flatten_offsets_and_albedo():
    a = Mesh.from_data("a", meshio.box(), (0.1, 0.2, 0.3))
    b = Mesh.from_data("b", meshio.plane(size=2.0, subdivisions=2), (0.5, 0.5, 0.5))
    s = _scene_with([a, b])
    v, f, n, alb = s.flatten()
    assert len(v) == len(a.vertices) + len(b.vertices) and s.n_triangles == 12 + 8
    assert np.array_equal(f[12:], b.faces + len(a.vertices))
    assert np.allclose(alb[:12], [0.1, 0.2, 0.3]) and np.allclose(alb[12:], 0.5)
    assert np.array_equal(n[12:], b.corner_normals)
    lo, hi = s.bounds()
    assert np.allclose(lo, [-1, -0.5, -1]) and np.allclose(hi, [1, 0.5, 1])


def test_animation_rotate_and_translate():
    box = meshio.box((1.0, 0.0, 0.0), 0.2)
    rot = Mesh.from_data("r", box, animation=Animation("rotate", axis=(0, 1, 0), degrees_per_second=90.0,
                                                        pivot=(0, 0, 0)))
    moved = rot.at_time(1.0)  # +90 degrees about +Y: +X goes to -Z
    assert np.allclose(moved.vertices.mean(0), [0, 0, -1], atol=1e-6)
    assert np.allclose(moved.corner_normals, rot.corner_normals @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T,
                       atol=1e-6)
    assert rot.at_time(0.0) is rot and np.allclose(rot.at_time(4.0).vertices, rot.vertices, atol=1e-5)
    tr = Mesh.from_data("t", box, animation=Animation("translate", velocity=(0, 2, 0)))
    assert np.allclose(tr.at_time(0.5).vertices - tr.vertices, [0, 1, 0])
    s = _scene_with([rot, tr])
    assert s.is_animated
    v0, *_ = s.flatten(0.0)
    v1, *_ = s.flatten(1.0)
    assert np.allclose(v1[:len(box.vertices)].mean(0), [0, 0, -1], atol=1e-6)
    assert np.allclose(v1[len(box.vertices):] - v0[len(box.vertices):], [0, 2, 0])
    lo, hi = s.bounds(1.0)
    assert hi[1] > 2.0


def test_toml_animation_default_pivot(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text('[[mesh]]\nshape = "box"\nsize = 0.2\ntranslate = [1, 0, 0]\n'
                 '[mesh.animation]\ndegrees_per_second = 45\n')
    s = load_scene(str(p))
    anim = s.meshes[0].animation
    assert anim.kind == "rotate" and anim.pivot == (1.0, 0.0, 0.0) and anim.axis == (0.0, 1.0, 0.0)
    # rotating about its own centre: the centre stays put
    assert np.allclose(s.meshes[0].at_time(1.0).vertices.mean(0), [1, 0, 0], atol=1e-6)


def test_animation_validation():
    with pytest.raises(InputError):
        Animation("spin")
    with pytest.raises(InputError):
        Animation("rotate", axis=(0, 0, 0), degrees_per_second=1.0)


def test_cached_camera_pose_is_read_only_and_follows_the_camera():
    """Camera.basis/view_rotation/view_matrix are cached per pose: the arrays must be read-only (a
    caller's in-place edit would corrupt every later frame) and must follow a moved camera."""
    a = Camera(eye=[0.0, 1.0, 3.0], target=[0.0, 0.5, 0.0])  # lists: the cache key is made of floats
    b = Camera(eye=(1.0, 2.0, 3.0), target=(0.0, 0.5, 0.0), up=(0.0, 0.0, 1.0))
    for cam in (a, b):
        rot, m = cam.view_rotation(), cam.view_matrix()
        with pytest.raises(ValueError):
            rot[0, 0] = 2.0
        f = np.subtract(cam.target, cam.eye) / np.linalg.norm(np.subtract(cam.target, cam.eye))
        r = np.cross(f, cam.up) / np.linalg.norm(np.cross(f, cam.up))
        assert np.allclose(rot, [r, np.cross(r, f), -f], atol=1e-12)
        assert np.allclose(m[:3, 3], -rot @ np.asarray(cam.eye), atol=1e-12)
    assert not np.allclose(a.view_rotation(), b.view_rotation())
