"""Property-based tests (hypothesis) over random triangle soups, cameras and settings, through the
library: the rasterizer (upload_scene / rasterize / resolve_gbuffer) and the whole pipeline
(pipeline.render on a tiny Scene). Whatever the input: no crash, finite values, 0 <= ao <= 1, and
coverage that agrees with trimesh's independent ray cast (tests/raycast.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from raycast import compare_with_raycast

from warp_sshao.errors import InputError
from warp_sshao.render.raster import rasterize, resolve_gbuffer, upload_scene
from warp_sshao.scene import meshio
from warp_sshao.scene.camera import Camera
from warp_sshao.scene.files import DEFAULT_LIGHTING, Mesh, Scene
from warp_sshao.settings import Settings

PROFILE = dict(max_examples=25, deadline=None, derandomize=True, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
COVERAGE_AGREEMENT = 0.99  # pixel centres exactly on a shared edge may go either way
CHANNEL_NAMES_FINITE = ("R", "G", "B", "A", "Z", "ao")


# --- strategies ---------------------------------------------------------------------------------------
@st.composite
def soups(draw, max_tris=40):
    """(vertices (3n, 3) float32, faces (n, 3) int32): random triangles around the origin, of mixed
    sizes, some of them thin or degenerate (hypothesis' shrinking also likes exact zeros)."""
    n = draw(st.integers(1, max_tris))
    seed = draw(st.integers(0, 2**32 - 1))
    spread = draw(st.sampled_from([0.1, 0.35, 0.8]))
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.6, 0.6, (n, 1, 3))
    v = centres + rng.normal(0, spread, (n, 3, 3))
    if draw(st.booleans()):  # a few sliver/degenerate triangles: one corner on (or near) the opposite edge
        k = rng.integers(0, n, max(1, n // 5))
        t = rng.uniform(0, 1, (len(k), 1))
        v[k, 2] = v[k, 0] * t + v[k, 1] * (1 - t) + rng.normal(0, 1e-4, (len(k), 3)) * draw(st.sampled_from([0.0, 1.0]))
    return v.reshape(-1, 3).astype(np.float32), np.arange(3 * n, dtype=np.int32).reshape(n, 3)


@st.composite
def cameras(draw, max_side=24):
    """Look-at cameras around the soup: any direction, near or far (sometimes inside the soup),
    narrow to wide fields of view, tiny images of any aspect."""
    theta = draw(st.floats(0.05, math.pi - 0.05))
    phi = draw(st.floats(0, 2 * math.pi))
    dist = draw(st.sampled_from([0.4, 1.5, 3.0, 6.0]))
    d = np.array([math.sin(theta) * math.cos(phi), math.cos(theta), math.sin(theta) * math.sin(phi)])
    target = np.array([draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5))])
    eye = target + dist * d
    return Camera(eye=tuple(eye), target=tuple(target), up=(0.0, 1.0, 0.0),
                  fov_y_deg=draw(st.floats(10.0, 150.0)), width=draw(st.integers(1, max_side)),
                  height=draw(st.integers(1, max_side)), near=draw(st.sampled_from([0.01, 0.1, 0.5])),
                  far=draw(st.sampled_from([100.0, dist + 0.2])))  # dist + 0.2: the far plane cuts the soup


render_settings = st.builds(
    Settings,
    method=st.sampled_from(["ssao", "sshao", "ssdo", "gt", "reference", "gbuffer"]),
    samples=st.integers(1, 12),
    bands=st.integers(1, 4),
    radius=st.one_of(st.none(), st.floats(1e-3, 5.0), st.just(math.inf)),
    seed=st.integers(0, 2**31 - 1),
    distances=st.sampled_from(["volume", "sphere"]),
    range_check=st.booleans(),
    interleave=st.booleans(),
    deinterleave=st.booleans(),
    lowpass_sigma_deg=st.floats(0.0, 90.0),
    gt_rays=st.integers(1, 12),
)


# --- checks -------------------------------------------------------------------------------------------
def _check_gbuffer(g: dict, n_tris: int):
    for k, a in g.items():
        assert np.isfinite(a).all(), k
    cov = g["coverage"]
    assert set(np.unique(cov)) <= {0.0, 1.0}
    hit = cov > 0
    assert ((g["prim_index"] >= 0) == hit).all()
    assert g["prim_index"].max(initial=-1) < n_tris
    assert (g["depth"][hit] > 0).all() and (g["depth"][~hit] == 0).all()
    assert np.allclose(g["depth"][hit], -g["position"][hit][:, 2], rtol=1e-6)
    for name in ("sh_normal", "geo_normal"):
        length = np.linalg.norm(g[name], axis=-1)
        assert np.allclose(length[hit], 1.0, atol=1e-3), name
        assert (length[~hit] == 0).all(), name
    # the geometric normal faces the camera (the view ray comes in against it)
    assert (np.einsum("ij,ij->i", g["geo_normal"][hit], g["position"][hit]) <= 1e-6).all()


def _check_coverage(g: dict, vertices, faces, camera):
    tri, cov, depth = compare_with_raycast(g, vertices, faces, camera)
    assert cov >= COVERAGE_AGREEMENT, (cov, tri, depth)
    assert depth <= 1e-3, depth  # where both see the same triangle they agree on its depth


# --- rasterizer ---------------------------------------------------------------------------------------
@hsettings(**PROFILE)
@given(soup=soups(), camera=cameras())
def test_raster_random_soup_matches_raycast(soup, camera):
    v, f = soup
    normals = np.zeros((len(f), 3, 3), np.float32) + np.float32([0, 1, 0])
    albedo = np.full((len(f), 3), 0.5, np.float32)
    ds = upload_scene(v, f, normals, albedo, device="cpu")
    g = resolve_gbuffer(rasterize(ds, camera), ds).numpy()
    _check_gbuffer(g, len(f))
    _check_coverage(g, v, f, camera)


# --- whole pipeline -----------------------------------------------------------------------------------
def _scene(v, f, camera) -> Scene | None:
    try:
        data = meshio.from_arrays(v, f, source="soup")  # validation + crease normals, like a loaded file
    except InputError:
        return None  # all triangles degenerate: not a renderable scene (the loader says so)
    mesh = Mesh.from_data("soup", data, (0.7, 0.6, 0.5))
    return Scene("soup", [mesh], DEFAULT_LIGHTING, camera, {}, "soup")


@hsettings(**PROFILE)
@given(soup=soups(max_tris=25), camera=cameras(), settings=render_settings)
def test_render_random_scene(soup, camera, settings):
    from warp_sshao.render.pipeline import render

    v, f = soup
    scene = _scene(v, f, camera)
    assume(scene is not None)
    sv, sf, _, _ = scene.flatten()
    res = render(scene, settings, camera, device="cpu")
    assert res.radius > 0 and not math.isnan(res.radius)
    ch = res.channels()
    for k, a in ch.items():
        assert a.shape == (camera.height, camera.width), k
        assert np.isfinite(a).all(), k
    _check_gbuffer(res.gbuffer.numpy(), len(sf))
    _check_coverage(res.gbuffer.numpy(), sv, sf, camera)
    hit = ch["A"] > 0
    if settings.method == "gbuffer":
        assert res.occlusion is None
        return
    ao = ch["ao"]
    assert ((ao >= 0) & (ao <= 1)).all(), (ao.min(), ao.max())
    assert (ao[~hit] == 0).all()
    rgb = np.stack([ch["R"], ch["G"], ch["B"]], -1)
    assert (rgb >= -1e-6).all(), rgb.min()  # radiance is clamped non-negative
    assert (rgb[~hit] == 0).all()
    for name in ("shV", "shT"):
        keys = [k for k in ch if k.startswith(name + ".")]
        if keys:
            assert len(keys) == settings.bands ** 2
    img = res.display_image()
    assert img.shape == (camera.height, camera.width, 3) and np.isfinite(img).all()


@hsettings(**{**PROFILE, "max_examples": 10})
@given(soup=soups(max_tris=15), camera=cameras(max_side=16),
       method=st.sampled_from(["ssao", "sshao", "ssdo", "gt"]), seed=st.integers(0, 1000))
def test_render_is_deterministic(soup, camera, method, seed):
    """Same inputs and seed: bit-identical buffers (every channel)."""
    from warp_sshao.render.pipeline import render

    v, f = soup
    scene = _scene(v, f, camera)
    assume(scene is not None)
    s = Settings(method=method, samples=6, seed=seed, gt_rays=8)
    a = render(scene, s, camera, device="cpu").channels()
    b = render(scene, s, camera, device="cpu").channels()
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k].view(np.uint32), b[k].view(np.uint32)), k


@pytest.mark.parametrize("where", ["inside", "behind", "empty"])
def test_library_degenerate_views(where):
    """A camera inside a closed box, a scene entirely behind the camera and a view of nothing: all
    render, with finite (and, without geometry, all-zero) buffers."""
    from warp_sshao.render.pipeline import render

    box = meshio.box((0.0, 0.0, 0.0), 1.0)
    cam = {"inside": Camera(eye=(0.1, 0.05, 0.2), target=(0.0, 0.0, -1.0), width=12, height=10),
           "behind": Camera(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 8.0), width=12, height=10),
           "empty": Camera(eye=(0.0, 5.0, 0.0), target=(0.0, 9.0, 0.0), up=(0.0, 0.0, 1.0), width=12, height=10)}[where]
    scene = Scene("box", [Mesh.from_data("box", box)], DEFAULT_LIGHTING, cam, {}, "box")
    for method in ("ssao", "sshao", "ssdo", "gt", "reference"):
        res = render(scene, Settings(method=method, samples=4, gt_rays=8), cam, device="cpu")
        ch = res.channels()
        assert all(np.isfinite(a).all() for a in ch.values()), method
        assert ((ch["ao"] >= 0) & (ch["ao"] <= 1)).all()
        if where == "inside":
            assert ch["A"].min() == 1.0
        else:
            assert ch["A"].max() == 0.0
            assert all((ch[k] == 0).all() for k in ("R", "G", "B", "ao", "Z")), method
