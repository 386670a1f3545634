"""Tests of warp_sshao.render.occlusion.raytraced (gt and reference): tiny numpy scenes, G-buffers from the
rasterizer, checked against closed forms and against an independent ray caster (trimesh.ray with
Embree through embreex, i.e. not Warp).

Tolerances, honestly:
  * open surfaces: the estimators are "open minus occluded", so every band of shV / shT (and ao = 1)
    is exact up to float32 rounding (1e-5), not only band 0;
  * same rays traced by Embree: per-ray visibility agrees except for rays grazing an edge or a
    surface (< 0.5 % here); ao / shT then agree to float32 rounding plus the weight of those rays;
  * independent rays: two unbiased stratified estimates differ by Monte Carlo noise; we check the
    image-mean difference (< 0.01) and that the per-pixel RMSE is below 3 sigma, sigma from the
    i.i.d. variance of the ratio estimator (an upper bound for stratified sampling);
  * SH shading of a cap light with bands = 4 differs from the exact integral by the truncation of
    the clamped cosine (about 4 % at this light), which is what the reference image exists to show.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from warp_sshao import sh
from warp_sshao.render.occlusion import METHODS, Frame
from warp_sshao.render.occlusion import raytraced as RT
from warp_sshao.render.raster import rasterize, resolve_gbuffer, upload_scene
from warp_sshao.runtime import parallel
from warp_sshao.scene.camera import Camera
from warp_sshao.scene.lights import DistantLight, Environment, Lighting
from warp_sshao.settings import Settings

ALBEDO = np.array([0.8, 0.6, 0.4], np.float32)


# --- scenes -----------------------------------------------------------------------------------------
def grid(origin, u, v, n):
    t = np.linspace(0.0, 1.0, n + 1)
    a, b = np.meshgrid(t, t)
    verts = np.asarray(origin, float) + a.ravel()[:, None] * np.asarray(u, float) + b.ravel()[:, None] * np.asarray(v, float)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    p, q, r, s = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return verts, np.concatenate([np.stack([p, q, r], 1), np.stack([q, s, r], 1)])


def merge(parts):
    """parts: (vertices, faces, corner_normals or None) -> flattened arrays (flat normals where None)."""
    vs, fs, ns, off = [], [], [], 0
    for v, f, n in parts:
        if n is None:
            fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            fn /= np.linalg.norm(fn, axis=1, keepdims=True)
            n = np.repeat(fn[:, None], 3, axis=1)
        vs.append(v)
        fs.append(f + off)
        ns.append(n.reshape(-1, 3))
        off += len(v)
    return (np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32),
            np.concatenate(ns).astype(np.float32))


def plane_scene():
    return merge([(*grid((-10, 0, -10), (20, 0, 0), (0, 0, 20), 3), None)])


def corner_scene():
    return merge([(*grid((0, 0, 0), (2, 0, 0), (0, 0, 2), 4), None),
                  (*grid((0, 0, 0), (0, 2, 0), (0, 0, 2), 4), None),
                  (*grid((0, 0, 0), (2, 0, 0), (0, 2, 0), 4), None)])


def sphere_on_plane():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v = np.asarray(s.vertices) + [0.0, 0.5, 0.0]
    f = np.asarray(s.faces)
    smooth = np.asarray(s.vertex_normals)[f]  # per-corner smooth normals: shading != geometric
    return merge([(*grid((-2, 0, -2), (4, 0, 0), (0, 0, 4), 2), None), (v, f, smooth)])


PLANE_CAM = Camera(eye=(0.3, 2.0, 2.5), target=(0.0, 0.0, 0.0), fov_y_deg=50, width=32, height=32)
CORNER_CAM = Camera(eye=(2.2, 1.8, 2.2), target=(0.25, 0.1, 0.25), fov_y_deg=50, width=32, height=32)
SPHERE_CAM = Camera(eye=(0.4, 1.4, 2.2), target=(0.0, 0.3, 0.0), fov_y_deg=50, width=32, height=32)


def setup(scene, camera, radius=1.0, lighting=None, bands=3, progress=False):
    v, f, n = scene
    ds = upload_scene(v, f, n, np.repeat(ALBEDO[None], len(f), 0), device="cpu")
    g = resolve_gbuffer(rasterize(ds, camera), ds)
    frame = Frame(camera=camera, radius=radius, light_sh=np.zeros((bands * bands, 3)), scene=ds,
                  lighting=lighting, world_to_camera=camera.view_rotation(), progress=progress)
    return g, frame, (v, f)


# --- independent ray caster ---------------------------------------------------------------------------
def embree_visible(vf, camera, origins_cam, dirs_cam, radius):
    """1 where the ray (camera space) hits nothing within `radius`, traced in WORLD space by Embree."""
    v, f = vf
    mesh = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f), process=False)
    rot = camera.view_rotation()
    eye = np.asarray(camera.eye, np.float64)
    o = origins_cam.reshape(-1, 3).astype(np.float64) @ rot + eye  # x_w = R^T x_c + eye
    d = dirs_cam.reshape(-1, 3).astype(np.float64) @ rot
    loc, ray, _ = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    vis = np.ones(len(o))
    if len(ray):
        dist = np.linalg.norm(loc - o[ray], axis=1)
        vis[ray[dist < radius]] = 0.0
    return vis.reshape(dirs_cam.shape[:-1])


def numpy_estimate(n, dirs, vis, bands):
    """shV, shT, ao of the module's estimators from directions (P, K, 3) and visibility (P, K),
    in float64."""
    cos = np.einsum("pkc,pc->pk", dirs, n)
    c = cos / cos.sum(axis=1, keepdims=True)
    y = sh.sh_basis_np(dirs.reshape(-1, 3), bands).reshape(dirs.shape[0], dirs.shape[1], -1)
    occ = 1.0 - vis
    k = dirs.shape[1]
    hv = np.stack([sh.zonal_rotate_np(sh.hemisphere_zonal(bands), m, bands) for m in n])
    ct = np.stack([sh.zonal_rotate_np(sh.clamped_cosine_zonal(bands), m, bands) for m in n])
    shv = hv - (2 * np.pi / k) * np.einsum("pk,pkj->pj", occ, y)
    sht = ct - np.einsum("pk,pk,pkj->pj", occ, c, y)
    return shv, sht, 1.0 - np.sum(occ * c, axis=1), c


def stratified_dirs(normals, k, rng):
    """Independent (numpy RNG) jittered-grid uniform hemisphere directions about each normal."""
    from warp_sshao.sampling import coarse_grid, square_to_uniform_hemisphere_np, tangent_frame_np

    a, b = coarse_grid(k)
    i = np.arange(k)
    p = len(normals)
    u1 = (i % a + rng.random((p, k))) / a
    u2 = (i // a + rng.random((p, k))) / b
    local = square_to_uniform_hemisphere_np(np.stack([u1, u2], -1).reshape(-1, 2)).reshape(p, k, 3)
    return np.einsum("pij,pkj->pki", tangent_frame_np(normals), local)


# --- (1) open plane -----------------------------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.5, math.inf])
def test_open_plane_is_exact(radius):
    g, frame, _ = setup(plane_scene(), PLANE_CAM, radius=radius)
    res = RT.gt(g, frame, Settings(method="gt", bands=4, gt_rays=64))
    assert res.radiance is None and res.bands == 4
    gb = g.numpy()
    cov = gb["coverage"] > 0
    assert cov.sum() > 0.5 * cov.size
    ao, shv, sht = res.ao.numpy(), res.shV.numpy(), res.shT.numpy()
    np.testing.assert_allclose(ao[cov], 1.0, atol=1e-6)
    n = gb["sh_normal"][cov]
    ct = np.stack([sh.zonal_rotate_np(sh.clamped_cosine_zonal(4), m, 4) for m in n])
    hv = np.stack([sh.zonal_rotate_np(sh.hemisphere_zonal(4), m, 4) for m in n])
    np.testing.assert_allclose(sht[cov], ct, atol=1e-5)  # all bands: control variate
    np.testing.assert_allclose(shv[cov], hv, atol=1e-5)
    # empty pixels stay 0
    assert np.all(ao[~cov] == 0) and np.all(sht[~cov] == 0) and np.all(shv[~cov] == 0)


# --- (2) same rays, independent engine -----------------------------------------------------------------
@pytest.mark.parametrize("which", ["corner", "sphere"])
def test_same_rays_agree_with_embree(which):
    scene, cam = (corner_scene(), CORNER_CAM) if which == "corner" else (sphere_on_plane(), SPHERE_CAM)
    radius = 1.0
    g, frame, vf = setup(scene, cam, radius=radius)
    d = RT.trace_debug(g, frame, Settings(method="gt", bands=3, gt_rays=64))
    cov = g.numpy()["coverage"] > 0
    dirs, vis_w, org = d["dirs"][cov], d["visible"][cov], d["origin"][cov]
    vis_e = embree_visible(vf, cam, np.repeat(org[:, None], dirs.shape[1], 1), dirs, radius)
    flips = vis_e != vis_w
    assert flips.mean() < 5e-3, flips.mean()
    n = g.numpy()["sh_normal"][cov].astype(np.float64)
    # the kernel's own rays projected in numpy: the estimator is what the docstring says
    shv_w, sht_w, ao_w, c = numpy_estimate(n, dirs.astype(np.float64), vis_w, 3)
    np.testing.assert_allclose(d["ao"][cov], ao_w, atol=2e-5)
    np.testing.assert_allclose(d["shT"][cov][:, :9], sht_w, atol=2e-5)
    np.testing.assert_allclose(d["shV"][cov][:, :9], shv_w, atol=1e-4)
    # Embree's visibility: equal up to the weight of the flipped rays
    _, _, ao_e, _ = numpy_estimate(n, dirs.astype(np.float64), vis_e, 3)
    diff = np.abs(d["ao"][cov] - ao_e)
    assert np.all(diff <= np.sum(flips * c, axis=1) + 2e-5)
    assert abs(np.mean(d["ao"][cov] - ao_e)) < 1e-3
    assert 0.2 < d["ao"][cov].mean() < 0.99  # there is occlusion to compare


@pytest.mark.parametrize("which", ["corner", "sphere"])
def test_independent_rays_within_mc_error(which):
    scene, cam = (corner_scene(), CORNER_CAM) if which == "corner" else (sphere_on_plane(), SPHERE_CAM)
    radius = 1.0
    g, frame, vf = setup(scene, cam, radius=radius)
    ao = RT.gt(g, frame, Settings(method="gt", gt_rays=256)).ao.numpy()
    gb = g.numpy()
    cov = gb["coverage"] > 0
    n = gb["sh_normal"][cov].astype(np.float64)
    # independent directions AND an independent offset choice (the textbook 1e-4 * max(depth, 1))
    org = gb["position"][cov] + gb["geo_normal"][cov] * (1e-4 * np.maximum(gb["depth"][cov], 1.0))[:, None]
    k = 64
    dirs = stratified_dirs(n, k, np.random.default_rng(123))
    vis = embree_visible(vf, cam, np.repeat(org[:, None], k, 1), dirs, radius)
    _, _, ao_i, c = numpy_estimate(n, dirs, vis, 1)
    # i.i.d. variance of the ratio estimator (upper bound for stratified): var(K c_i (V_i - ao)) / K
    g_i = k * c * (vis - ao_i[:, None])
    var_i = g_i.var(axis=1) / k
    diff = ao[cov] - ao_i
    assert abs(diff.mean()) < 0.01
    rmse = math.sqrt(np.mean(diff**2))
    sigma = math.sqrt(np.mean(var_i * (1.0 + 64 / 256)))  # both estimates' variances
    assert rmse < 3 * sigma + 1e-4, (rmse, sigma)


# --- (3) shT at 4096 rays -------------------------------------------------------------------------------
def test_sht_4096_rays_matches_numpy_projection():
    cam = Camera(eye=(0.9, 0.5, 0.9), target=(0.3, 0.1, 0.3), fov_y_deg=40, width=8, height=6)
    radius = math.inf
    g, frame, vf = setup(sphere_on_plane(), cam, radius=radius)
    d = RT.trace_debug(g, frame, Settings(method="gt", bands=4, gt_rays=4096))
    cov = g.numpy()["coverage"] > 0
    assert cov.sum() >= 30
    dirs, org = d["dirs"][cov].astype(np.float64), d["origin"][cov]
    vis_e = embree_visible(vf, cam, np.repeat(org[:, None], dirs.shape[1], 1), dirs, radius)
    n = g.numpy()["sh_normal"][cov].astype(np.float64)
    shv_e, sht_e, _, c = numpy_estimate(n, dirs, vis_e, 4)
    flips = vis_e != d["visible"][cov]
    assert flips.mean() < 1e-3
    y = np.abs(sh.sh_basis_np(dirs.reshape(-1, 3), 4)).reshape(dirs.shape[0], dirs.shape[1], 16)
    allowance = np.einsum("pk,pk,pkj->pj", flips, c, y)  # what the flipped rays can change
    err = np.abs(d["shT"][cov] - sht_e)
    assert np.all(err <= 1e-4 + allowance), err.max()
    clean = flips.sum(axis=1) == 0  # most pixels: no flip at all (measured: 1 ray of 188k flipped)
    assert clean.mean() > 0.8
    assert err[clean].max() < 1e-5  # float32 accumulation of 4096 terms (measured 5e-7)
    ao = d["ao"][cov]
    assert ao.min() < 0.9 and ao.max() > 0.3  # occluded and open-ish pixels among them


# --- (4) radius ------------------------------------------------------------------------------------------
def test_radius_tiny_open_and_inf():
    scene = corner_scene()
    s = Settings(method="gt", gt_rays=64)
    g, frame, _ = setup(scene, CORNER_CAM, radius=1e-6)
    cov = g.numpy()["coverage"] > 0
    np.testing.assert_allclose(RT.gt(g, frame, s).ao.numpy()[cov], 1.0, atol=1e-6)
    frame.radius = math.inf
    ao_inf = RT.gt(g, frame, s).ao.numpy()
    frame.radius = 1e3  # larger than the scene: the same rays, the same hits
    np.testing.assert_array_equal(RT.gt(g, frame, s).ao.numpy(), ao_inf)
    frame.radius = 0.3
    ao_small = RT.gt(g, frame, s).ao.numpy()
    assert np.all(np.isfinite(ao_inf)) and ao_inf.min() >= 0 and ao_inf.max() <= 1
    assert np.all(ao_inf[cov] <= ao_small[cov] + 1e-6)  # same rays: more radius, more occlusion
    assert ao_inf[cov].mean() < ao_small[cov].mean() - 0.01


# --- (5) reference ---------------------------------------------------------------------------------------
def test_reference_open_plane_cap_light_exact():
    light = DistantLight(direction=(0.3, 1.0, 0.2), color=(1.0, 0.5, 0.25), angular_radius_deg=5.0)
    sky = np.array([0.1, 0.2, 0.3])
    lighting = Lighting(lights=(light,), sky=tuple(sky))
    g, frame, _ = setup(plane_scene(), PLANE_CAM, radius=1.0, lighting=lighting, bands=4)
    res = RT.reference(g, frame, Settings(method="reference", bands=4, gt_rays=64))
    cov = g.numpy()["coverage"] > 0
    nl = float(np.dot([0.0, 1.0, 0.0], light.direction))  # fully above the horizon
    expected = ALBEDO * (np.asarray(light.color) * nl / math.pi + sky)
    rad = res.radiance.numpy()
    np.testing.assert_allclose(rad[cov], np.broadcast_to(expected, rad[cov].shape), rtol=1e-5, atol=1e-6)
    assert np.all(rad[~cov] == 0)

    # gt shaded with bands = 4 SH lighting: the truncated product, close to the reference
    light_sh = sh.rotate(lighting.sh(4), PLANE_CAM.view_rotation())
    sht = RT.gt(g, frame, Settings(method="gt", bands=4, gt_rays=64)).shT.numpy()
    rgb = ALBEDO * np.maximum(np.einsum("hwk,kc->hwc", sht, light_sh), 0.0)  # docs/conventions.md shading
    n_cam = g.numpy()["sh_normal"][cov][0]
    trunc = ALBEDO * (sh.zonal_rotate_np(sh.clamped_cosine_zonal(4), n_cam, 4) @ light_sh)
    np.testing.assert_allclose(rgb[cov], np.broadcast_to(trunc, rgb[cov].shape), rtol=1e-4)
    rel = np.abs(rgb[cov] / expected - 1.0)
    assert rel.max() < 0.06  # ~4 %: the clamped cosine's bands >= 4 that SH shading drops


@pytest.mark.parametrize("degrees", [0.25, 5.0, 40.0])
def test_reference_unshadowed_cap_exact_any_size(degrees):
    # 1 - cos a and sin^2 a come from float64: even a 0.25 degree cap is exact to float32 rounding
    light = DistantLight(direction=(-0.2, 1.0, 0.1), color=(2.0, 1.0, 0.5), angular_radius_deg=degrees)
    g, frame, _ = setup(plane_scene(), PLANE_CAM.with_size(12, 12), radius=1.0, lighting=Lighting(lights=(light,)))
    rad = RT.reference(g, frame, Settings(method="reference", gt_rays=16)).radiance.numpy()
    cov = g.numpy()["coverage"] > 0
    expected = ALBEDO * np.asarray(light.color) * np.dot([0, 1, 0], light.direction) / math.pi
    np.testing.assert_allclose(rad[cov], np.broadcast_to(expected, rad[cov].shape), rtol=2e-6)


def test_large_tilted_plane_no_self_hits():
    # big triangles far from the origin, not aligned with any axis: the ray offset must still clear them
    size, a, b = 1000.0, 0.37, -0.21
    v, f, n = merge([(*grid((-size, 0, -size), (2 * size, 0, 0), (0, 0, 2 * size), 1), None)])
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    rz = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
    rot = rz @ rx
    scene = ((v @ rot.T).astype(np.float32), f, (n @ rot.T).astype(np.float32))
    eye, target = np.array([300.0, 1.5, 40.0]) @ rot.T, np.array([270.0, 0.0, 30.0]) @ rot.T
    cam = Camera(eye=tuple(eye), target=tuple(target), up=tuple(rot[:, 1]), fov_y_deg=60, width=24, height=24,
                 far=1e5)
    g, frame, _ = setup(scene, cam, radius=math.inf)
    cov = g.numpy()["coverage"] > 0
    assert cov.mean() > 0.3
    np.testing.assert_allclose(RT.gt(g, frame, Settings(method="gt", gt_rays=256)).ao.numpy()[cov], 1.0, atol=1e-6)


def cap_integral_quadrature(n, axis, half_angle, m=2000):
    """int_cap max(0, n.w) dw by a fine midpoint grid in (cos theta, phi) about the axis."""
    from warp_sshao.sampling import tangent_frame_np

    cm = math.cos(half_angle)
    z = 1 - (np.arange(m) + 0.5) / m * (1 - cm)
    phi = 2 * np.pi * (np.arange(m) + 0.5) / m
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz**2)
    w = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3) @ tangent_frame_np(axis).T
    return np.maximum(w @ n, 0).sum() * (2 * np.pi * (1 - cm)) / (m * m)


def test_reference_cap_straddling_horizon():
    # a big cap half below the plane's horizon: plain MC branch, against quadrature
    axis = np.array([1.0, 0.1, 0.0])
    axis /= np.linalg.norm(axis)
    light = DistantLight(direction=tuple(axis), color=(1.0, 1.0, 1.0), angular_radius_deg=30.0)
    g, frame, _ = setup(plane_scene(), PLANE_CAM, radius=1.0, lighting=Lighting(lights=(light,)))
    rad = RT.reference(g, frame, Settings(method="reference", gt_rays=256)).radiance.numpy()
    cov = g.numpy()["coverage"] > 0
    integral = cap_integral_quadrature(np.array([0.0, 1.0, 0.0]), axis, light.half_angle)
    expected = ALBEDO * light.radiance[0] * integral / math.pi
    rel = rad[cov] / expected - 1.0
    # unbiased: the image mean is within 2e-3; per pixel, stratified MC with the horizon cutting the
    # cap: std ~0.9 % at 256 rays (3.5 % at 64, 0.23 % at 1024 measured), max over 1024 pixels ~4 %
    assert np.all(np.abs(rel.mean(axis=0)) < 2e-3)
    assert rel.std() < 0.015 and np.abs(rel).max() < 0.06


def test_reference_shadowed_cap_in_corner():
    # cap lights with occlusion: a light from the open octant lights every face fully (control variate:
    # exact), a light from behind the wall x = 0 shadows the floor and leaves that wall black.
    light = DistantLight(direction=(1.0, 1.0, 1.0), color=(1.0, 1.0, 1.0), angular_radius_deg=3.0)
    g, frame, _ = setup(corner_scene(), CORNER_CAM, radius=math.inf, lighting=Lighting(lights=(light,)))
    rad = RT.reference(g, frame, Settings(method="reference", gt_rays=64)).radiance.numpy()
    gb = g.numpy()
    cov = gb["coverage"] > 0
    # the +x, +y, +z faces all see the light at n.l = 1/sqrt(3), and nothing is between them and it
    open_val = ALBEDO * (1 / math.sqrt(3)) / math.pi
    np.testing.assert_allclose(rad[cov], np.broadcast_to(open_val, rad[cov].shape), rtol=1e-4)
    light2 = DistantLight(direction=(-1.0, 1.0, 0.5), color=(1.0, 1.0, 1.0), angular_radius_deg=3.0)
    frame.lighting = Lighting(lights=(light2,))
    rad2 = RT.reference(g, frame, Settings(method="reference", gt_rays=64)).radiance.numpy()
    assert np.all(rad2 >= 0)
    n_cam = gb["sh_normal"]
    n_world = n_cam @ CORNER_CAM.view_rotation()
    floor = cov & (n_world[..., 1] > 0.9)
    unshadowed = ALBEDO[0] * np.dot([0, 1, 0], light2.direction) / math.pi
    assert np.all(rad2[floor][:, 0] <= unshadowed * (1 + 1e-4))
    assert np.any(rad2[floor][:, 0] < 0.5 * unshadowed)  # the wall x = 0 casts a shadow on the floor
    wall_x = cov & (n_world[..., 0] > 0.9)
    assert np.all(rad2[wall_x] == 0)  # the light is behind it


def write_exr(path, rgb):
    import OpenEXR

    chans = {c: np.ascontiguousarray(rgb[..., k], np.float32) for k, c in enumerate("RGB")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans).write(str(path))
    return str(path)


def test_reference_environment_matches_numpy_lookup(tmp_path):
    h, w = 16, 32
    jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rgb = np.stack([0.2 + ii / w, 0.1 + jj / h, 0.5 + 0.3 * np.sin(ii / 3.0)], -1)  # not symmetric
    env = Environment(write_exr(tmp_path / "env.exr", rgb), scale=1.5)
    lighting = Lighting(sky=(0.05, 0.05, 0.05), environment=env)
    g, frame, _ = setup(corner_scene(), CORNER_CAM, radius=1.0, lighting=lighting)
    d = RT.trace_debug(g, frame, Settings(method="reference", gt_rays=64), shade=True)
    cov = g.numpy()["coverage"] > 0
    dirs, vis = d["dirs"][cov].astype(np.float64), d["visible"][cov]
    n = g.numpy()["sh_normal"][cov].astype(np.float64)
    cos = np.einsum("pkc,pc->pk", dirs, n)
    c = cos / cos.sum(axis=1, keepdims=True)
    world = dirs.reshape(-1, 3) @ CORNER_CAM.view_rotation()
    L = lighting.radiance(world).reshape(dirs.shape)
    expected = ALBEDO * np.einsum("pk,pk,pkc->pc", c, vis, L)
    # texel look-ups agree except (rarely) for a direction on a texel boundary (float32 vs float64)
    np.testing.assert_allclose(d["radiance"][cov], expected, rtol=1e-3, atol=1e-5)
    assert np.mean(np.abs(d["radiance"][cov] - expected) < 1e-5 + 1e-5 * expected) > 0.95


def test_reference_constant_environment_open_plane(tmp_path):
    env = Environment(write_exr(tmp_path / "c.exr", np.full((4, 8, 3), [0.5, 1.0, 2.0])))
    g, frame, _ = setup(plane_scene(), PLANE_CAM, radius=1.0, lighting=Lighting(environment=env))
    rad = RT.reference(g, frame, Settings(method="reference", gt_rays=16)).radiance.numpy()
    cov = g.numpy()["coverage"] > 0
    np.testing.assert_allclose(rad[cov], np.broadcast_to(ALBEDO * [0.5, 1.0, 2.0], rad[cov].shape), rtol=1e-5)


# --- plumbing -------------------------------------------------------------------------------------------
def test_registered_deterministic_and_shared_rays():
    assert METHODS["gt"] is RT.gt and METHODS["reference"] is RT.reference
    light = DistantLight(direction=(0.2, 1.0, 0.4))
    g, frame, _ = setup(sphere_on_plane(), SPHERE_CAM, radius=1.0, lighting=Lighting(lights=(light,), sky=(0.2,) * 3))
    s = Settings(method="gt", gt_rays=32, seed=7)
    a, b = RT.gt(g, frame, s), RT.gt(g, frame, s)
    np.testing.assert_array_equal(a.ao.numpy(), b.ao.numpy())
    np.testing.assert_array_equal(a.shT.numpy(), b.shT.numpy())
    ref = RT.reference(g, frame, s)
    np.testing.assert_array_equal(ref.ao.numpy(), a.ao.numpy())
    np.testing.assert_array_equal(ref.shV.numpy(), a.shV.numpy())
    assert ref.radiance is not None and np.all(ref.radiance.numpy() >= 0)
    other = RT.gt(g, frame, s.with_(seed=8)).ao.numpy()
    assert not np.array_equal(other, a.ao.numpy())
    # the thread count and the tiling do not change the result
    try:
        parallel.set_threads(1)
        np.testing.assert_array_equal(RT.gt(g, frame, s).ao.numpy(), a.ao.numpy())
    finally:
        parallel.set_threads(None)


def test_mesh_cache_follows_camera_and_contents():
    g, frame, (v, f) = setup(corner_scene(), CORNER_CAM)
    RT.clear_cache()
    m1 = RT.camera_mesh(frame.scene, CORNER_CAM)
    assert RT.camera_mesh(frame.scene, CORNER_CAM) is m1
    pts = m1.points.numpy()
    view = CORNER_CAM.view_matrix()
    np.testing.assert_allclose(pts, v @ view[:3, :3].T + view[:3, 3], atol=1e-5)
    assert RT.camera_mesh(frame.scene, SPHERE_CAM) is not m1
    # same camera, new contents (a re-uploaded, moved scene) -> rebuilt
    v2 = v + np.float32(0.5)
    ds2 = upload_scene(v2, f, np.zeros((3 * len(f), 3), np.float32), np.zeros((len(f), 3), np.float32), device="cpu")
    m3 = RT.camera_mesh(ds2, SPHERE_CAM)
    view = SPHERE_CAM.view_matrix()
    np.testing.assert_allclose(m3.points.numpy()[0], view[:3, :3] @ v2[0] + view[:3, 3], atol=1e-5)


class FakeBar:
    def __init__(self, total, raise_at=None):
        self.total, self.count, self.calls, self.raise_at, self.closed = total, 0, 0, raise_at, False

    def update(self, n):
        self.calls += 1
        if self.raise_at is not None and self.calls >= self.raise_at:
            raise KeyboardInterrupt
        self.count += n

    def close(self):
        self.closed = True


def test_progress_bar_counts_rows(monkeypatch):
    bars = []
    monkeypatch.setattr(RT, "_progress_bar", lambda total, desc, enabled: bars.append(FakeBar(total)) or bars[-1])
    cam = CORNER_CAM.with_size(8, 40)
    g, frame, _ = setup(corner_scene(), cam, progress=True)
    RT.gt(g, frame, Settings(method="gt", gt_rays=4))
    assert bars[0].total == 8 * 40 and bars[0].count == 8 * 40 and bars[0].calls == 3 and bars[0].closed


def test_tiles_bound_rays_per_launch():
    for shape, k in [((240, 320), 64), ((240, 320), 1024), ((7, 5000), 65536), ((1, 1), 1)]:
        tiles = RT.tiles_for(shape, k, "cpu")
        cover = np.zeros(shape, int)
        for r0, r1, c0, c1 in tiles:
            cover[r0:r1, c0:c1] += 1
            assert r1 - r0 <= RT.ROWS_PER_BLOCK
            assert (r1 - r0) * (c1 - c0) * k <= max(RT.RAYS_PER_LAUNCH_CPU, k)
        assert np.all(cover == 1)


def test_long_rows_split_into_column_spans(monkeypatch):
    monkeypatch.setattr(RT, "RAYS_PER_LAUNCH_CPU", 64 * 5)  # 5 pixels of 64 rays per launch
    g, frame, _ = setup(corner_scene(), CORNER_CAM.with_size(12, 6))
    s = Settings(method="gt", gt_rays=64)
    a = RT.gt(g, frame, s).ao.numpy()
    monkeypatch.undo()
    np.testing.assert_array_equal(RT.gt(g, frame, s).ao.numpy(), a)


def test_interrupt_stops_promptly(monkeypatch):
    bars = []
    monkeypatch.setattr(RT, "_progress_bar",
                        lambda total, desc, enabled: bars.append(FakeBar(total, raise_at=1)) or bars[-1])
    cam = CORNER_CAM.with_size(8, 16 * 12)  # 12 blocks
    g, frame, _ = setup(corner_scene(), cam, progress=True)
    with pytest.raises(KeyboardInterrupt):
        RT.gt(g, frame, Settings(method="gt", gt_rays=4))
    assert bars[0].closed
    assert bars[0].calls <= parallel.tile_count("cpu") + 1 < 12  # workers quit after their block


@pytest.mark.parametrize("empty", [False, True])
def test_empty_scene_and_background(empty):
    cam = Camera(eye=(0, 5, 0), target=(0, 6, 1), width=8, height=8)  # looking away from the plane
    scene = plane_scene()
    if empty:
        scene = (scene[0][:0], scene[1][:0], scene[2][:0])
    g, frame, _ = setup(scene, cam, lighting=Lighting(sky=(1, 1, 1)))
    res = RT.reference(g, frame, Settings(method="reference", gt_rays=8))
    assert np.all(res.ao.numpy() == 0) and np.all(res.radiance.numpy() == 0)
    assert np.all(res.shT.numpy() == 0) and np.all(res.shV.numpy() == 0)


def test_want_shv_false_skips_shv_only():
    g, frame, _ = setup(corner_scene(), CORNER_CAM)
    s = Settings(method="gt", gt_rays=16)
    full = RT.gt(g, frame, s)
    frame.want_shv = False
    part = RT.gt(g, frame, s)
    assert part.shV is None
    np.testing.assert_array_equal(part.shT.numpy(), full.shT.numpy())
    np.testing.assert_array_equal(part.ao.numpy(), full.ao.numpy())


def test_pipeline_renders_gt_and_reference():
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import Mesh, Scene

    light = DistantLight(direction=(0.3, 1.0, 0.2), color=(1.0, 0.5, 0.25))
    v, f, n = plane_scene()
    scene = Scene(name="plane", meshes=[Mesh("plane", v, f, n.reshape(-1, 3, 3), ALBEDO)],
                  lighting=Lighting(lights=(light,)), camera=PLANE_CAM.with_size(16, 16))
    out = {}
    for m in ("gt", "reference"):
        r = render(scene, Settings(method=m, bands=4, gt_rays=16, radius=1.0), device="cpu")
        out[m] = r.rgb.numpy()
        cov = r.gbuffer.numpy()["coverage"] > 0
        np.testing.assert_allclose(r.occlusion.ao.numpy()[cov], 1.0, atol=1e-6)
    expected = ALBEDO * np.asarray(light.color) * np.dot([0, 1, 0], light.direction) / math.pi
    np.testing.assert_allclose(out["reference"][cov], np.broadcast_to(expected, out["reference"][cov].shape), rtol=1e-5)
    assert np.abs(out["gt"][cov] / expected - 1).max() < 0.06
