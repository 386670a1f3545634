"""SSSHO / SSAO / SSDO kernels: analytic cases, pattern unbiasedness, band-1 equivalence."""
import math

import numpy as np
import pytest
from occ_util import CORNER_CAMERA, corner_scene, frame_for, gbuffer_for, plane_scene

from warp_sshao import sh
from warp_sshao.render.occlusion import METHODS
from warp_sshao.render.occlusion.sshao import sshao
from warp_sshao.sampling import interleaved_pattern
from warp_sshao.scene.camera import Camera
from warp_sshao.settings import Settings


def test_open_plane_is_open_and_shT_is_the_clamped_cosine():
    v, f = plane_scene()
    cam = Camera(eye=(0, 1.5, 2), target=(0, 0, 0), width=48, height=32)
    g, _ = gbuffer_for(v, f, cam)
    for bands in (1, 2, 3, 4):
        res = sshao(g, frame_for(cam, 0.5, bands=bands), Settings(samples=16, bands=bands, visibility="points"))
        cov = g.coverage.numpy() > 0
        n = g.sh_normal.numpy()[cov][0]
        assert np.all(res.ao.numpy()[cov] == pytest.approx(1.0, abs=1e-6))
        want = sh.zonal_rotate_np(sh.clamped_cosine_zonal(bands), n, bands)
        sht = res.shT.numpy()[cov][:, : bands * bands]
        assert np.allclose(sht, want[None], atol=1e-5)
        shv = res.shV.numpy()[cov][:, : bands * bands]
        assert np.allclose(shv, sh.zonal_rotate_np(sh.hemisphere_zonal(bands), n, bands)[None], atol=1e-5)


def ray_ao_near_walls(d1, d2, radius, n=400):
    """Cosine-weighted visibility of a floor point at distances d1, d2 from two perpendicular walls
    (infinite extent), rays blocked within `radius`: quadrature over the hemisphere."""
    th = (np.arange(n) + 0.5) / n * (math.pi / 2)
    ph = (np.arange(4 * n) + 0.5) / (4 * n) * 2 * math.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    wx, wz = np.sin(T) * np.cos(P), np.sin(T) * np.sin(P)  # floor normal +y; walls at x = 0 and z = 0
    with np.errstate(divide="ignore"):
        t1 = np.where(wx < 0, d1 / -wx, np.inf)
        t2 = np.where(wz < 0, d2 / -wz, np.inf)
    blocked = np.minimum(t1, t2) < radius
    w = np.cos(T) * np.sin(T)
    return 1.0 - (blocked * w).sum() / w.sum()


def test_inside_corner_matches_closed_form():
    v, f = corner_scene()
    g, _ = gbuffer_for(v, f, CORNER_CAMERA)
    radius = 0.6
    res = sshao(g, frame_for(CORNER_CAMERA, radius, bands=3), Settings(samples=64, bands=3, seed=1, distances="sphere",
                                                                       visibility="points"))
    pos_cam = g.position.numpy()
    cov = g.coverage.numpy() > 0
    # back to world space: floor pixels near both walls
    m = CORNER_CAMERA.view_matrix()
    world = (pos_cam.reshape(-1, 3) - m[:3, 3]) @ m[:3, :3]
    world = world.reshape(pos_cam.shape)
    on_floor = cov & (np.abs(world[..., 1]) < 1e-4)
    sel = on_floor & (world[..., 0] < 1.0) & (world[..., 2] < 1.0)
    assert sel.sum() >= 100
    ao = res.ao.numpy()
    want = np.array([ray_ao_near_walls(x, z, radius) for x, z in zip(world[sel][:, 0], world[sel][:, 2])])
    # 64 stratified samples per pixel: sampling error ~0.05 per pixel, the mean much tighter
    err = ao[sel] - want
    assert np.abs(err).max() < 0.2 and np.sqrt(np.mean(err ** 2)) < 0.05 and abs(err.mean()) < 0.015, \
        (np.abs(err).max(), np.sqrt(np.mean(err ** 2)), err.mean())
    # right in the corner (both walls within 5% of R) a quarter of the cosine-weighted hemisphere is open
    deep = on_floor & (world[..., 0] < 0.03) & (world[..., 2] < 0.03)
    if deep.any():
        assert np.all(np.abs(ao[deep] - 0.25) < 0.15)
    # far from both walls the floor is open
    open_sel = on_floor & (world[..., 0] > 1.2) & (world[..., 2] > 1.2)
    assert open_sel.sum() > 4 and np.all(ao[open_sel] > 0.97)


def test_interleaved_sets_average_to_one_set_of_16N():
    v, f = corner_scene()
    g, _ = gbuffer_for(v, f, CORNER_CAMERA)
    n = 32
    settings = Settings(samples=n, bands=3, interleave=False, visibility="points")
    frame = frame_for(CORNER_CAMERA, 0.6, bands=3)
    pat = interleaved_pattern(n, seed=7)
    per_set = [sshao(g, frame, settings, pattern=pat[s:s + 1]) for s in range(16)]
    mean_v = np.mean([r.shV.numpy() for r in per_set], axis=0)
    mean_t = np.mean([r.shT.numpy() for r in per_set], axis=0)
    union = sshao(g, frame, settings.with_(samples=16 * n), pattern=pat.reshape(1, 16 * n, 4))
    cov = g.coverage.numpy() > 0
    # shV weights are uniform (2 pi / N): the mean of the sets *is* the union estimate
    assert np.abs(mean_v[cov] - union.shV.numpy()[cov]).max() < 1e-4
    # shT weights are normalised per set: equal up to the per-set normalisation
    assert np.abs(mean_t[cov] - union.shT.numpy()[cov]).max() < 0.01
    # and the union agrees with an independent 4096-direction pattern (unbiased)
    ref = sshao(g, frame, settings.with_(samples=4096),
                pattern=interleaved_pattern(256, seed=99).reshape(1, 4096, 4))
    err = np.abs(union.ao.numpy()[cov] - ref.ao.numpy()[cov])
    assert err.mean() < 0.01 and err.max() < 0.08


def test_one_band_sshao_equals_ssao_and_ssdo_ao():
    v, f = corner_scene()
    g, _ = gbuffer_for(v, f, CORNER_CAMERA)
    frame = frame_for(CORNER_CAMERA, 0.6, bands=1)
    s = Settings(samples=16, bands=1, visibility="points")
    a = METHODS["sshao"](g, frame, s).ao.numpy()
    b = METHODS["ssao"](g, frame, s).ao.numpy()
    c = METHODS["ssdo"](g, frame, s).ao.numpy()
    assert np.abs(a - b).max() < 1e-5 and np.abs(b - c).max() < 1e-6
    assert (a < 0.9).mean() > 0.05  # the corner really occludes


def test_range_check_removes_distant_occluders():
    # A small plate floating far in front of a floor: without the range check it darkens the floor
    # below it on screen; with it (R small) the floor stays open.
    from occ_util import merge, quad_grid
    v, f = merge([quad_grid((-5, 0, -5), (10, 0, 0), (0, 0, 10), 4),
                  quad_grid((-0.3, 0.8, 0.5), (0.6, 0, 0), (0, 0, 0.6), 2)])
    cam = Camera(eye=(0, 2.5, 3.0), target=(0, 0, 0), width=48, height=48)
    g, _ = gbuffer_for(v, f, cam)
    prim = g.prim_index.numpy()
    floor = (prim >= 0) & (prim < 32)
    on = METHODS["ssao"](g, frame_for(cam, 0.3), Settings(samples=16, range_check=True)).ao.numpy()
    off = METHODS["ssao"](g, frame_for(cam, 0.3), Settings(samples=16, range_check=False)).ao.numpy()
    assert on[floor].min() > off[floor].min() + 0.1


def test_ssdo_open_plane_matches_sh_shading():
    v, f = plane_scene()
    cam = Camera(eye=(0, 1.5, 2), target=(0, 0, 0), width=32, height=24)
    g, _ = gbuffer_for(v, f, cam, albedo=0.5)
    rng = np.random.default_rng(0)
    light = rng.uniform(0, 1, (9, 3))
    light[0] += 2.0
    res = METHODS["ssdo"](g, frame_for(cam, 0.5, light_sh=light, bands=3), Settings(samples=256, bands=3))
    cov = g.coverage.numpy() > 0
    n = g.sh_normal.numpy()[cov][0]
    t = sh.zonal_rotate_np(sh.clamped_cosine_zonal(3), n, 3)
    want = 0.5 * (t @ light)
    got = res.radiance.numpy()[cov]
    assert np.abs(got - want).max() < 0.05 * want.max()


@pytest.mark.parametrize("bands,range_check,samples", [(3, True, 8), (4, False, 8), (2, True, 8), (3, True, 5), (3, True, 40)])
def test_warp_kernel_equals_numpy_twin(bands, range_check, samples):
    """The kernel (16 pixel lanes on CPU, 64 pixels wide: 4 full lane groups) against the per-pixel
    numpy twin; 5 samples, an odd count; 40, two chunks of the sample mask (``sshao.MASK_BITS``)."""
    from occ_util import merge, quad_grid
    from twins.sshao_numpy import sshao_numpy

    v, f = merge([*[(vv, ff) for vv, ff in [corner_scene()]],
                  quad_grid((0.5, 0.3, 0.5), (0.4, 0, 0), (0, 0.2, 0.3), 2)])
    g, _ = gbuffer_for(v, f, CORNER_CAMERA)
    s = Settings(samples=samples, bands=bands, range_check=range_check, seed=3, visibility="points")
    res = sshao(g, frame_for(CORNER_CAMERA, 0.6, bands=bands), s)
    gb = g.numpy()
    ao, shv, sht = sshao_numpy(gb["position"], gb["sh_normal"], gb["geo_normal"], CORNER_CAMERA, 0.6,
                               interleaved_pattern(samples, 3), samples, bands, range_check=range_check)
    nb = bands * bands
    # float32 kernel vs float64 twin: a sample within rounding of the occlusion threshold may flip,
    # so compare per pixel and allow a tiny fraction of pixels to differ by one sample's weight
    d = np.abs(res.shT.numpy()[..., :nb] - sht).max(axis=-1)
    assert np.mean(d < 1e-4) > 0.995, np.mean(d < 1e-4)
    dv = np.abs(res.shV.numpy()[..., :nb] - shv).max(axis=-1)
    assert np.mean(dv < 1e-3) > 0.995
    assert np.mean(np.abs(res.ao.numpy() - ao) < 1e-4) > 0.995


@pytest.mark.parametrize("deinterleave,lowpass", [(True, 12.0), (False, 20.0), (True, 0.0)])
def test_fused_frame_equals_sh_buffer_path(deinterleave, lowpass):
    """Shading in the sampling kernel and filtering (irradiance, ao) gives the image and ao of
    filtering the SH buffers and shading them (blur, low-pass and the dot product are linear)."""
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import load_scene

    scene = load_scene("figure1")
    cam = scene.camera.with_size(64, 48)
    s = Settings(method="sshao", visibility="points", samples=8, bands=3, deinterleave=deinterleave,
                 lowpass_sigma_deg=lowpass)
    a = render(scene, s, cam, device="cpu", want_sh=True)
    b = render(scene, s, cam, device="cpu", want_sh=False)
    assert b.occlusion.shT is None and a.occlusion.shT is not None
    ra, rb = a.rgb.numpy(), b.rgb.numpy()
    assert np.abs(ra - rb).max() <= 1e-5 * max(1.0, ra.max())
    assert np.abs(a.occlusion.ao.numpy() - b.occlusion.ao.numpy()).max() < 1e-5


@pytest.mark.parametrize("method", ["ssao", "sshao", "ssdo"])
def test_frames_do_not_make_the_derived_gbuffer_channels(method):
    """A frame reads the albedo through the triangle id: depth, albedo, coverage and the geometric
    normal (resolve does not write them) are only made when someone asks, and then match resolve's."""
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import load_scene

    scene = load_scene("figure1")
    cam = scene.camera.with_size(48, 32)
    r = render(scene, Settings(method=method, samples=8), cam, device="cpu", want_sh=False)
    assert r.gbuffer._derived is None
    g = r.gbuffer.numpy()
    cov = g["prim_index"] >= 0
    assert np.array_equal(g["coverage"] > 0, cov)
    assert np.allclose(g["depth"][cov], -g["position"][cov][:, 2]) and np.all(g["depth"][~cov] == 0)
    n = g["geo_normal"][cov]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", n, g["position"][cov]) <= 1e-6)  # faces the camera
    assert np.all(np.einsum("ij,ij->i", n, g["sh_normal"][cov]) >= -1e-6)  # on the shading normal's side


@pytest.mark.parametrize("method,bands,fused,interleave,samples", [
    ("ssao", 1, False, True, 12), ("sshao", 3, True, True, 12), ("sshao", 4, False, True, 12),
    ("sshao", 2, False, False, 12), ("sshao", 3, False, True, 70), ("ssdo", 3, False, True, 12)])
def test_pixel_lanes_equal_one_pixel_per_thread(monkeypatch, method, bands, fused, interleave, samples):
    """The CPU build shades 16 pixels per thread (parallel.CPU_LANES); the one-lane build is what CUDA
    runs. Both on this CPU, on an image whose width (37) leaves a partial lane group and whose corner
    is background, so that whole groups of empty pixels skip the sample loop: the same result. 70
    samples: SSSHO's three chunks of the sample mask, the last partial (``sshao.MASK_BITS``)."""
    from warp_sshao.runtime import parallel
    v, f = corner_scene()
    cam = Camera(eye=(2.2, 1.8, 2.2), target=(0.6, 0.3, 0.6), fov_y_deg=60, width=37, height=23)
    g, _ = gbuffer_for(v, f, cam)
    cov = g.coverage.numpy() > 0
    assert 0.1 < cov.mean() < 0.95
    rng = np.random.default_rng(3)
    light = rng.uniform(0.0, 1.0, (bands * bands, 3))
    frame = frame_for(cam, 0.5, light_sh=light, bands=bands)
    if fused:
        frame.fused_light, frame.want_shv = light, False
    s = Settings(samples=samples, bands=bands, interleave=interleave, visibility="points")

    def outputs():
        res = METHODS[method](g, frame, s)
        return {k: getattr(res, k).numpy() for k in ("ao", "shV", "shT", "radiance", "lit")
                if getattr(res, k) is not None}

    eight = outputs()
    monkeypatch.setattr(parallel, "CPU_LANES", 1)
    one = outputs()
    assert eight.keys() == one.keys() and len(eight) >= 1
    for k in eight:
        assert eight[k].shape == one[k].shape
        assert np.abs(eight[k] - one[k]).max() < 1e-5, k
        assert np.all(eight[k][~cov] == 0.0), k
    assert np.abs(next(iter(eight.values()))[cov]).max() > 0.0
