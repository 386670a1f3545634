"""Rasterizer against an independent ray cast, exact-once coverage, clipping and determinism."""
import numpy as np
import pytest
import warp as wp
from raycast import compare_with_raycast

from warp_sshao.render.raster import (
    EMPTY_KEY,
    camera_vertices,
    raster_params,
    rasterize,
    rasterize_triangles,
    resolve_gbuffer,
    upload_scene,
)
from warp_sshao.runtime import buffers
from warp_sshao.scene.camera import Camera


def gbuffer_of(vertices, faces, camera, normals=None, albedo=None):
    f = len(faces)
    normals = np.zeros((f, 3, 3), np.float32) + [0, 1, 0] if normals is None else normals
    albedo = np.full((f, 3), 0.5, np.float32) if albedo is None else albedo
    ds = upload_scene(vertices, faces, normals, albedo, device="cpu")
    return resolve_gbuffer(rasterize(ds, camera), ds).numpy(), ds


def random_soup(rng, n):
    centres = rng.uniform(-1, 1, (n, 1, 3))
    v = (centres + rng.normal(0, 0.35, (n, 3, 3))).reshape(-1, 3)
    return v.astype(np.float32), np.arange(3 * n, dtype=np.int32).reshape(n, 3)


def grid_plane(n, size, y=0.0, jitter=0.0, rng=None):
    xs = np.linspace(-size, size, n + 1)
    x, z = np.meshgrid(xs, xs)
    v = np.stack([x.ravel(), np.full(x.size, y), z.ravel()], 1)
    if jitter:
        inner = (np.abs(v[:, 0]) < size - 1e-9) & (np.abs(v[:, 2]) < size - 1e-9)
        v[inner, 0] += rng.uniform(-jitter, jitter, inner.sum())
        v[inner, 2] += rng.uniform(-jitter, jitter, inner.sum())
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return v.astype(np.float32), faces.astype(np.int32)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_soup_matches_raycast(seed):
    rng = np.random.default_rng(seed)
    v, f = random_soup(rng, 60)
    cam = Camera(eye=tuple(rng.uniform(-1, 1, 3) + [0, 0, 4]), target=(0, 0, 0), fov_y_deg=float(rng.uniform(30, 70)),
                 width=64, height=int(rng.integers(32, 65)))
    g, _ = gbuffer_of(v, f, cam)
    tri, cov, depth = compare_with_raycast(g, v, f, cam)
    assert tri >= 0.995 and cov >= 0.995 and depth <= 1e-4, (tri, cov, depth)


def test_floor_under_and_behind_camera_is_clipped_correctly():
    v, f = grid_plane(6, 20.0, y=0.0)
    cam = Camera(eye=(0.3, 0.5, 1.0), target=(0, 0.2, -2), width=64, height=48, near=0.05)
    g, _ = gbuffer_of(v, f, cam)
    tri, cov, depth = compare_with_raycast(g, v, f, cam)
    assert g["coverage"].sum() > 0.3 * g["coverage"].size
    assert tri >= 0.995 and cov >= 0.995 and depth <= 1e-4, (tri, cov, depth)


def coverage_counts(v, f, cam):
    """How many triangles cover each pixel centre: each triangle rasterized alone with the
    production kernel, keys turned into 0/1 masks and summed."""
    ds = upload_scene(v, f, np.zeros((len(f), 3, 3), np.float32), np.zeros((len(f), 3), np.float32), device="cpu")
    params = raster_params(cam)
    verts = camera_vertices(ds, params)
    counts = np.zeros((cam.height, cam.width), np.int32)
    for t in range(len(f)):
        key = wp.full((cam.height, cam.width), value=wp.int64(EMPTY_KEY), dtype=wp.int64, device="cpu")
        behind = buffers.placeholder((1, 3), float, "cpu")  # the visibility pass: no G-buffer to lie behind
        wp.launch(rasterize_triangles, dim=1, inputs=[params, verts, ds.faces, t, 1, key, behind], device="cpu")
        counts += key.numpy() != EMPTY_KEY
    return counts


@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_tessellated_plane_covers_every_pixel_exactly_once(jitter):
    # Plane z = 0 seen head-on; with jitter 0 every vertex sits on a pixel corner or centre line, so
    # many pixel centres lie exactly on shared edges and vertices (the tie rule decides them).
    rng = np.random.default_rng(5)
    n, size = 8, 1.0
    v, f = grid_plane(n, size, jitter=jitter * (2 * size / n), rng=rng)
    v = v[:, [0, 2, 1]].copy()  # into the XY plane
    cam = Camera(eye=(0, 0, 2.0), target=(0, 0, 0), fov_y_deg=90.0, width=32, height=32)
    counts = coverage_counts(v, f, cam)
    # pixel centres strictly inside the plane's square
    proj = cam.pixel_rays() * 2.0  # hits z = 0 at distance 2
    inside = (np.abs(proj[..., 0]) < size - 1e-6) & (np.abs(proj[..., 1]) < size - 1e-6)
    assert inside.sum() > 100
    assert np.all(counts[inside] == 1), np.unique(counts[inside], return_counts=True)
    assert np.all(counts[~inside] <= 1)


def test_pixel_centres_on_vertices_and_edges_exactly_once():
    # A fan of triangles around a vertex exactly on a pixel centre, edges along pixel-centre lines.
    cam = Camera(eye=(0, 0, 1.0), target=(0, 0, 0), fov_y_deg=90.0, width=16, height=16)
    # pixel centre (8.5, 8.5) -> x = 2*8.5/16-1 = 0.0625
    c = 0.0625
    ring = [(c + 0.9 * np.cos(a), c + 0.9 * np.sin(a), 0.0) for a in np.linspace(0, 2 * np.pi, 13)[:-1]]
    ring += [(c + 0.9, c, 0.0), (c, c + 0.9, 0.0), (c - 0.9, c, 0.0), (c, c - 0.9, 0.0)]
    ang = np.arctan2(np.array(ring)[:, 1] - c, np.array(ring)[:, 0] - c)
    ring = [ring[k] for k in np.argsort(ang)]
    v = np.array([(c, c, 0.0)] + ring, np.float32)
    m = len(ring)
    f = np.array([[0, 1 + k, 1 + (k + 1) % m] for k in range(m)], np.int32)
    counts = coverage_counts(v, f, cam)
    assert counts[8, 8] == 1
    assert counts.max() == 1


def test_resolve_contract_and_determinism():
    rng = np.random.default_rng(9)
    v, f = random_soup(rng, 40)
    cam = Camera(eye=(0, 0, 4), target=(0, 0, 0), width=48, height=40)
    g1, _ = gbuffer_of(v, f, cam)
    g2, _ = gbuffer_of(v, f, cam)
    for k in g1:
        assert np.array_equal(g1[k], g2[k]), k
    empty = g1["prim_index"] < 0
    assert np.all(g1["coverage"][empty] == 0) and np.all(g1["depth"][empty] == 0)
    assert np.all(g1["position"][empty] == 0) and np.all(g1["sh_normal"][empty] == 0)
    cov = ~empty
    assert np.allclose(np.linalg.norm(g1["geo_normal"][cov], axis=-1), 1, atol=1e-5)
    assert np.allclose(np.linalg.norm(g1["sh_normal"][cov], axis=-1), 1, atol=1e-5)
    # geometric normal faces the camera (camera at the origin of camera space)
    assert np.all(np.einsum("...k,...k", g1["geo_normal"][cov], -g1["position"][cov]) >= -1e-6)
    assert np.allclose(g1["depth"][cov], -g1["position"][cov][:, 2])
    # position lies on the pixel-centre ray: x / -z and y / -z as in docs/conventions.md
    rays = cam.pixel_rays()
    p = g1["position"]
    assert np.allclose(p[cov][:, :2] / g1["depth"][cov][:, None], rays[cov][:, :2], atol=1e-5)


def test_threaded_rasterization_equals_single_launch():
    from warp_sshao.runtime import parallel

    rng = np.random.default_rng(3)
    v, f = random_soup(rng, 5000)
    cam = Camera(eye=(0, 0, 4), target=(0, 0, 0), width=64, height=48)
    ds = upload_scene(v, f, np.zeros((len(f), 3, 3), np.float32), np.zeros((len(f), 3), np.float32), device="cpu")
    try:
        parallel.set_threads(1)
        one = rasterize(ds, cam).key.numpy()
        parallel.set_threads(3)
        many = rasterize(ds, cam).key.numpy()
    finally:
        parallel.set_threads(None)
    assert np.array_equal(one, many)


@pytest.mark.parametrize("name", ["figure1", "corner", "spheres", "bunny", "stress", "dynamic"])
def test_builtin_scenes_match_raycast(name):
    from pathlib import Path

    from warp_sshao.scene.files import load_scene

    spec = name if name != "dynamic" else str(Path(__file__).resolve().parent.parent / "warp_sshao" / "scenes" / "dynamic.toml")
    scene = load_scene(spec)
    v, f, n, a = scene.flatten()
    cam = scene.camera.with_size(64, 48)
    ds = upload_scene(v, f, n, a, device="cpu")
    g = resolve_gbuffer(rasterize(ds, cam), ds).numpy()
    tri, cov, depth = compare_with_raycast(g, v, f, cam)
    assert tri >= 0.995 and cov >= 0.995 and depth <= 1e-4, (tri, cov, depth)


def test_resolve_lanes_equal_resolve_pixels(monkeypatch):
    """On CPU the resolve runs 16 pixels per thread with selects for branches; CUDA runs resolve_pixels,
    one pixel per thread. Both on this CPU, bit for bit, on a width (37) that leaves a partial lane
    group and on a soup that leaves background, edge-on and back-facing triangles in view."""
    from warp_sshao.runtime import parallel

    rng = np.random.default_rng(11)
    v, f = random_soup(rng, 60)
    cam = Camera(eye=(0, 0, 3.5), target=(0, 0, 0), width=37, height=23)
    lanes, _ = gbuffer_of(v, f, cam)
    monkeypatch.setattr(parallel, "CPU_LANES", 1)
    one, _ = gbuffer_of(v, f, cam)
    empty = one["prim_index"] < 0
    assert 0.05 < empty.mean() < 0.9
    assert lanes.keys() == one.keys()
    for k in one:
        assert np.array_equal(lanes[k], one[k]), k


def _exit_depths(v, f, cam, groups=None):
    """The exit layer as depths (0 where none) and the G-buffer's depth, for a bare triangle list. Its
    rows start with the plane's (``plane_rows``: the same rows, no exits)."""
    from warp_sshao.render.raster import exit_layer, plane_rows

    ds = upload_scene(v, f, np.zeros((len(f), 3, 3), np.float32) + [0, 1, 0], np.full((len(f), 3), 0.5, np.float32),
                      device="cpu", face_group=groups)
    g = resolve_gbuffer(rasterize(ds, cam), ds)
    rows, bare = exit_layer(g).numpy(), plane_rows(g).numpy()
    assert np.array_equal(rows[:, :3], g.plane.numpy()) and np.array_equal(bare[:, :3], g.plane.numpy())
    assert not bare[:, 3].any()
    return rows[:, 3].reshape(cam.height, cam.width), g.numpy()["depth"]


def test_exit_layer_is_where_the_ray_leaves_a_closed_mesh():
    """Against trimesh's ray caster: on a sphere and a box (closed, wound outward) each covered pixel's
    exit is the pixel ray's second hit; on an open plane and from inside the box there is none."""
    import trimesh

    from warp_sshao.scene.meshio import box, plane, uv_sphere

    s = uv_sphere((0.0, 0.0, 0.0), 0.5, 24, 48)
    b = box((1.1, 0.0, -0.4), (0.5, 0.8, 0.3))
    fl = plane((0.0, -0.6, 0.0), 4.0)
    parts = [(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)) for m in (s, b, fl)]
    v = np.concatenate([p[0] for p in parts])
    offs = np.cumsum([0] + [len(p[0]) for p in parts])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offs)])
    cam = Camera(eye=(0.4, 0.9, 2.5), target=(0.4, -0.1, 0.0), width=48, height=36, near=0.05)
    exit_d, depth = _exit_depths(v, f, cam)
    mesh = trimesh.Trimesh(v.astype(np.float64), f, process=False)
    rot = cam.view_rotation()
    dirs = cam.pixel_rays().reshape(-1, 3) @ rot
    loc, ray, tri = mesh.ray.intersects_location(np.repeat(np.asarray(cam.eye, float)[None], len(dirs), 0), dirs,
                                                 multiple_hits=True)
    d = (loc - np.asarray(cam.eye)) @ (-rot[2])
    want = np.zeros(len(dirs))
    closed = tri < len(s.faces) + len(b.faces)
    for k in range(len(dirs)):
        hits = np.sort(d[(ray == k) & closed])
        first_all = np.sort(d[ray == k])
        if len(hits) >= 2 and hits[0] == first_all[0]:  # a closed mesh is the visible surface
            want[k] = hits[1]
    want = want.reshape(depth.shape)
    has = want > 0
    assert has.sum() > 200 and (depth > 0).sum() - has.sum() > 200  # sphere and box pixels, and floor pixels
    assert np.array_equal(exit_d > 0, has)
    assert np.abs(exit_d[has] - want[has]).max() < 1e-5 * want[has].max()

    inside = Camera(eye=(1.1, 0.0, -0.4), target=(1.1, 0.0, -2.0), width=16, height=12, near=0.01)
    exit_in, depth_in = _exit_depths(v, f, inside)
    assert (depth_in > 0).all() and not (exit_in > 0).any()  # the box's inside faces away: unknown


def test_exit_layer_keeps_to_the_visible_mesh():
    """An open quad facing the camera in front of a closed box: the box's back faces lie behind the
    quad, but they are another mesh's, so the quad's pixels get no exit once the meshes are known."""
    from warp_sshao.scene.meshio import box

    b = box((0.0, 0.0, -1.0), 1.2)
    quad_v = np.array([[-0.2, -0.2, 0.5], [0.2, -0.2, 0.5], [0.2, 0.2, 0.5], [-0.2, 0.2, 0.5]], np.float32)
    quad_f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)  # counter-clockwise seen from +z, the camera's side
    bv, bf = np.asarray(b.vertices, np.float32), np.asarray(b.faces, np.int32)
    v = np.concatenate([bv, quad_v])
    f = np.concatenate([bf, quad_f + len(bv)])
    groups = np.r_[np.zeros(len(bf), np.int32), np.ones(2, np.int32)]
    cam = Camera(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), width=24, height=24, near=0.05)
    loose, depth = _exit_depths(v, f, cam)
    kept, _ = _exit_depths(v, f, cam, groups)
    quad = np.abs(depth - 2.5) < 1e-4
    box_px = np.abs(depth - 3.4) < 1e-4
    assert quad.sum() > 10 and box_px.sum() > 10
    assert (np.abs(loose[quad] - 4.6) < 1e-4).all()  # without groups: the box's far face
    assert not (kept[quad] > 0).any()
    # the box's own pixels keep their exits (the far face, or a side face near its outline)
    assert np.array_equal(kept[box_px], loose[box_px]) and (kept[box_px] > 3.5).all() and (kept[box_px] < 4.6 + 1e-4).all()
