"""Horizon and bitmask estimators (GTAO, VBAO, SSSHO --visibility) and the point estimator on exact
cases: open plane, floor beside walls and ramps (R infinite: the wedge V = (sin b1 + sin b2) / 2),
a sphere above the horizon (occlusion cos(t) (r/d)^2); lanes and the numpy reference."""
import math

import numpy as np
import pytest
from occ_util import frame_for, gbuffer_for, merge, plane_scene, quad_grid

from warp_sshao import sh
from warp_sshao.render.occlusion import METHODS
from warp_sshao.render.occlusion.horizon import j_np, q_exponents
from warp_sshao.scene.camera import Camera
from warp_sshao.settings import Settings

ESTIMATORS = [("gtao", "points"), ("vbao", "points"), ("sshao", "horizon"), ("sshao", "bitmask"), ("sshao", "points")]


def run(method, visibility, g, frame, **kw):
    return METHODS[method](g, frame, Settings(method=method, visibility=visibility, **kw))


def test_j_table_integrates_the_slice_moments():
    from scipy.integrate import quad
    deg = 4
    th = np.array([-2.9, -0.4, 0.3, 1.7, 3.1])
    got = j_np(deg, th)
    for i, (a, b) in enumerate(q_exponents(deg)):
        for t, g in zip(th, got[:, i]):
            want = quad(lambda u: math.cos(u) ** a * math.sin(u) ** b * abs(math.sin(u)), 0.0, t, points=[0.0])[0]
            assert abs(g - want) < 1e-9, (a, b, t)


@pytest.mark.parametrize("method,visibility", ESTIMATORS)
def test_open_plane_is_exactly_open(method, visibility):
    """Every pixel of an open plane, seen at a grazing angle and off-axis: ao = 1 and, for SSSHO, shT and
    shV the exact clamped-cosine and hemisphere projections (no snapping off the slice plane, slices
    uniform about the view vector, open minus occluded)."""
    v, f = plane_scene()
    cam = Camera(eye=(0.7, 0.35, 2), target=(-1.5, 0, -1), fov_y_deg=70, width=40, height=24)
    g, _ = gbuffer_for(v, f, cam)
    cov = g.coverage.numpy() > 0
    assert 0.3 < cov.mean() < 1.0
    bands = 3
    res = run(method, visibility, g, frame_for(cam, 0.5, bands=bands), bands=bands, samples=16)
    assert np.abs(res.ao.numpy()[cov] - 1.0).max() < 1e-6
    n = g.sh_normal.numpy()[cov][0]
    if method == "sshao":
        want = sh.zonal_rotate_np(sh.clamped_cosine_zonal(bands), n, bands)
        assert np.abs(res.shT.numpy()[cov][:, :9] - want).max() < 1e-5
        want_v = sh.zonal_rotate_np(sh.hemisphere_zonal(bands), n, bands)
        assert np.abs(res.shV.numpy()[cov][:, :9] - want_v).max() < 1e-5
    else:  # the bent normal's shV (band 1): the open hemisphere's
        want_v = sh.zonal_rotate_np(sh.hemisphere_zonal(2), n, 2)
        assert np.abs(res.shV.numpy()[cov][:, :4] - want_v).max() < 1e-5


def floor_pixels(g, cam):
    """World positions of the covered pixels and a mask of those on the floor y = 0."""
    m = cam.view_matrix()
    pos = g.position.numpy()
    world = ((pos.reshape(-1, 3) - m[:3, 3]) @ m[:3, :3]).reshape(pos.shape)
    cov = g.coverage.numpy() > 0
    return world, cov & (np.abs(world[..., 1]) < 1e-4)


# floor y = 0 between a wall at x = 0 (height H1) and a ramp rising from x = W at ALPHA, leaning
# away, of slant length L; both 40 long in z (infinite for the pixels near z = 0)
H1, W, ALPHA, L = 0.6, 1.2, math.radians(50.0), 0.8
WEDGE_CAMERA = Camera(eye=(0.6, 2.2, 1.3), target=(0.6, 0.0, 0.0), fov_y_deg=55, width=48, height=40)


def wedge_scene():
    ramp_dir = (L * math.cos(ALPHA), L * math.sin(ALPHA), 0.0)
    return merge([quad_grid((-5, 0, -20), (10, 0, 0), (0, 0, 40), 8),
                  quad_grid((0, 0, -20), (0, H1, 0), (0, 0, 40), 4),
                  quad_grid((W, 0, -20), ramp_dir, (0, 0, 40), 4)])


def wedge_ao(xw):
    """R infinite: each side's face, infinite along z, occludes exactly the directions below the
    elevation e of its top edge in the cross-section: a wedge with b = pi/2 - e, V = (sin b1 + sin b2)/2
    = (cos e1 + cos e2) / 2."""
    e1 = np.arctan2(H1, xw)
    e2 = np.arctan2(L * math.sin(ALPHA), W - xw + L * math.cos(ALPHA))
    return 0.5 * (np.cos(e1) + np.cos(e2))


# (estimator, settings, range of the mean error ao - exact, largest |error| allowed) on the floor
# pixels: measured (docs/horizon.md), with margins. The slice estimators see the faces only where
# they are on screen (slices near the walls' direction leave it first): ~0.03 too open at 32 steps.
# The point samples beyond a face land behind it from the camera's view only where the face hides
# them: seen from above most land on the floor behind the wall and count open (a measured +0.25).
WEDGE_CASES = [("gtao", "points", dict(slices=8, steps=32), (0.0, 0.05), 0.08),
               ("vbao", "points", dict(slices=8, steps=32, thickness=100.0), (0.0, 0.05), 0.08),
               ("sshao", "horizon", dict(slices=8, steps=32), (0.0, 0.05), 0.08),
               ("sshao", "bitmask", dict(slices=8, steps=32, thickness=100.0), (0.0, 0.05), 0.08),
               ("sshao", "points", dict(samples=256), (0.15, 0.35), 0.6)]


@pytest.mark.parametrize("method,visibility,kw,mean_range,max_tol", WEDGE_CASES)
def test_wedge_between_wall_and_ramp(method, visibility, kw, mean_range, max_tol):
    v, f = wedge_scene()
    g, _ = gbuffer_for(v, f, WEDGE_CAMERA)
    world, floor = floor_pixels(g, WEDGE_CAMERA)
    sel = floor & (world[..., 0] > 0.05) & (world[..., 0] < W - 0.05) & (np.abs(world[..., 2]) < 0.5)
    want = wedge_ao(world[sel][:, 0])
    assert sel.sum() > 100 and want.min() < 0.8 and want.max() - want.min() > 0.1  # a real, varying wedge
    frame = frame_for(WEDGE_CAMERA, math.inf, bands=1)
    frame.scene_extent = 4.0  # R infinite: samples and the bias scale with the extent that matters here
    res = run(method, visibility, g, frame, bands=1, **kw)
    err = res.ao.numpy()[sel] - want
    assert mean_range[0] < err.mean() < mean_range[1] and np.abs(err).max() < max_tol, (err.mean(), np.abs(err).max())


@pytest.mark.parametrize("method,visibility,bands,fused", [
    ("gtao", "points", 3, False), ("sshao", "bitmask", 3, True), ("sshao", "horizon", 4, False)])
def test_pixel_lanes_equal_one_pixel_per_thread(monkeypatch, method, visibility, bands, fused):
    """The CPU build (16 pixel lanes) and the one-lane build CUDA runs, on this CPU: an image width (37)
    with a partial lane group and background in a corner (``test_occlusion``'s twin)."""
    from occ_util import corner_scene

    from warp_sshao.runtime import parallel
    v, f = corner_scene()
    cam = Camera(eye=(2.2, 1.8, 2.2), target=(0.6, 0.3, 0.6), fov_y_deg=60, width=37, height=23)
    g, _ = gbuffer_for(v, f, cam)
    cov = g.coverage.numpy() > 0
    assert 0.1 < cov.mean() < 0.95
    light = np.random.default_rng(3).uniform(0.0, 1.0, (bands * bands, 3))
    frame = frame_for(cam, 0.5, light_sh=light, bands=bands)
    if fused:
        frame.fused_light, frame.want_shv = light, False

    def outputs():
        res = run(method, visibility, g, frame, bands=bands, slices=3, steps=5)
        return {k: getattr(res, k).numpy() for k in ("ao", "shV", "shT", "lit") if getattr(res, k) is not None}

    many = outputs()
    monkeypatch.setattr(parallel, "CPU_LANES", 1)
    one = outputs()
    assert many.keys() == one.keys() and len(many) >= 1
    ao = many["lit"][..., 3] if fused else many["ao"]
    assert (ao[cov] < 0.9).mean() > 0.05  # the corner occludes
    for k in many:
        assert np.abs(many[k] - one[k]).max() < 1e-5, k
        assert np.all(many[k][~cov] == 0.0), k


SPHERE_C, SPHERE_R = np.array([0.0, 0.45, 0.0]), 0.2
SPHERE_CAMERA = Camera(eye=(0.0, 2.0, 1.6), target=(0.0, 0.0, 0.0), fov_y_deg=50, width=48, height=40)


def sphere_scene():
    from warp_sshao.scene.meshio import uv_sphere
    s = uv_sphere(tuple(SPHERE_C), SPHERE_R, 24, 48)
    floor = quad_grid((-5, 0, -5), (10, 0, 0), (0, 0, 10), 8)
    v, f = merge([floor, (np.asarray(s.vertices), np.asarray(s.faces))])
    return v, f


# (estimator, settings, range of the mean error, largest |error| allowed) on the floor's ao
# 1 - cos(t) (r/d)^2 under a floating sphere, measured (docs/horizon.md), with margins. The horizon
# takes the sphere for a column down to the floor (over-occludes, -0.049); the bitmask with a depth
# thickness of the sphere's diameter covers a little more than the sphere (-0.030); the points see
# it as what it is up to the samples behind it from the camera's view (+0.021). With a thin fallback
# thickness the exit layer gives the sphere its own thickness along each ray (-0.006, at most 0.072);
# without it the same bitmask sees a shell and leaves the floor too open (+0.028).
SPHERE_CASES = [("gtao", "points", dict(slices=8, steps=32), (-0.08, -0.02), 0.8),
                ("sshao", "horizon", dict(slices=8, steps=32), (-0.08, -0.02), 0.8),
                ("vbao", "points", dict(slices=8, steps=32, thickness=0.4), (-0.05, -0.01), 0.45),
                ("sshao", "bitmask", dict(slices=8, steps=32, thickness=0.4), (-0.05, -0.01), 0.45),
                ("sshao", "points", dict(samples=256), (0.005, 0.04), 0.25),
                ("sshao", "bitmask", dict(slices=8, steps=32, thickness=0.02), (-0.02, 0.01), 0.12),
                ("sshao", "bitmask", dict(slices=8, steps=32, thickness=0.02, exit_layer=False), (0.015, 0.05), 0.25)]


@pytest.mark.parametrize("method,visibility,kw,mean_range,max_tol", SPHERE_CASES)
def test_floor_under_a_floating_sphere(method, visibility, kw, mean_range, max_tol):
    v, f = sphere_scene()
    g, _ = gbuffer_for(v, f, SPHERE_CAMERA)
    world, floor = floor_pixels(g, SPHERE_CAMERA)
    radius = 1.2
    dvec = SPHERE_C[None] - world[floor]
    d = np.linalg.norm(dvec, axis=1)
    want = 1.0 - dvec[:, 1] / d * (SPHERE_R / d) ** 2
    near = d < radius - 0.05
    assert near.sum() > 100 and want[near].min() < 0.85  # the sphere occludes these pixels visibly
    res = run(method, visibility, g, frame_for(SPHERE_CAMERA, radius, bands=1), bands=1, **kw)
    err = res.ao.numpy()[floor][near] - want[near]
    assert mean_range[0] < err.mean() < mean_range[1] and np.abs(err).max() < max_tol, (err.mean(), np.abs(err).max())


PANEL_SCENE = """
name = "panel"
description = "a 2 cm panel standing on a floor"
[camera]
eye = [0.0, 0.9, 1.3]
target = [0.0, 0.05, 0.0]
fov_y_deg = 45.0
width = 48
height = 36
[render]
radius = 0.5
[[mesh]]
name = "floor"
shape = "plane"
size = 4.0
[[mesh]]
name = "panel"
shape = "box"
size = [0.8, 0.4, 0.02]
translate = [0.0, 0.2, 0.0]
"""


def test_gtao_thin_compensation_behind_a_thin_panel(tmp_path):
    """The floor seen behind a 2 cm panel, R = 0.5, against the ray-traced truth (512 rays): GTAO's
    heightfield puts solid matter behind the panel's visible face and darkens that floor (mean -0.022,
    RMSE 0.059 measured); where the exit layer shows the occluder thin, XeGTAO's thin-occluder
    compensation halves the RMSE (0.029, mean -0.008)."""
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import load_scene
    path = tmp_path / "panel.toml"
    path.write_text(PANEL_SCENE)
    scene = load_scene(str(path))
    truth = render(scene, Settings(method="gt", gt_rays=512), device="cpu")
    cam = scene.camera
    xw = truth.gbuffer.position.numpy().astype(np.float64) @ cam.view_rotation() + np.asarray(cam.eye)
    behind = (truth.gbuffer.prim_index.numpy() >= 0) & (np.abs(xw[..., 1]) < 1e-4) & (xw[..., 2] < -0.01)
    assert behind.sum() > 300
    want = truth.occlusion.ao.numpy()[behind]
    plain, thin = (render(scene, Settings(method="gtao", exit_layer=ex), device="cpu").occlusion.ao.numpy()[behind]
                   - want for ex in (False, True))
    assert plain.mean() < -0.01 and np.sqrt(np.mean(plain ** 2)) > 0.04  # the heightfield's error is there
    assert np.sqrt(np.mean(thin ** 2)) < 0.7 * np.sqrt(np.mean(plain ** 2))
    assert abs(thin.mean()) < 0.5 * abs(plain.mean())
