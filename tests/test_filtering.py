"""The geometry-aware 4x4 blur: the CPU build (16 pixel lanes per thread) against the one-pixel
kernels CUDA runs, for every buffer type it filters and for the passes that shade; the fused SSAO
shading against the blur followed by the shading stage."""
import numpy as np
import pytest
import warp as wp
from occ_util import corner_scene, gbuffer_for

from warp_sshao import sh
from warp_sshao.render import filtering, shading
from warp_sshao.runtime import parallel
from warp_sshao.scene.camera import Camera
from warp_sshao.sh import vec16

TYPES = {1: wp.float32, 3: wp.vec3, 4: wp.vec4, 16: vec16}


def corner_gbuffer():
    # width 37: a partial lane group; the corner's creases and the background zero some weights; an
    # albedo per triangle, so that reading the wrong triangle's shows
    v, f = corner_scene()
    cam = Camera(eye=(2.2, 1.8, 2.2), target=(0.6, 0.3, 0.6), fov_y_deg=60, width=37, height=23)
    albedo = np.random.default_rng(3).uniform(0.2, 1.0, (len(f), 3))
    g, _ = gbuffer_for(v, f, cam, albedo=albedo)
    return g, cam


def blur_outputs(channels, g, src, scale):
    if channels == "shade_ao":
        q = shading.irradiance_quadric(np.linspace(0.2, 1.0, 27).reshape(9, 3), 3)
        rgb, ao = filtering.deinterleave_shade_ao(src, g, 0.5, q)
        return {"rgb": rgb.numpy(), "ao": ao.numpy()}
    if channels == "shade":
        rgb, ao = filtering.deinterleave_shade(src, g, 0.5)
        return {"rgb": rgb.numpy(), "ao": ao.numpy()}
    return {"out": filtering.deinterleave(src, g, 0.5, scale).numpy()}


@pytest.mark.parametrize("channels", [1, 3, 4, 16, "shade", "shade_ao"])
def test_blur_lanes_equal_one_pixel_kernels(monkeypatch, channels):
    g, cam = corner_gbuffer()
    cov = g.coverage.numpy() > 0
    assert 0.1 < cov.mean() < 0.95
    n = {"shade": 4, "shade_ao": 1}.get(channels, channels)
    rng = np.random.default_rng(5)
    data = rng.uniform(0.0, 1.0, (cam.height, cam.width, n)).astype(np.float32)
    dtype = TYPES[n]
    src = wp.array(data[..., 0] if n == 1 else data, dtype=dtype, device="cpu")
    scale = None if channels in ("shade", "shade_ao") else (0.7 if n == 1 else dtype(*np.linspace(0.5, 1.0, n)))
    lanes = blur_outputs(channels, g, src, scale)
    monkeypatch.setattr(parallel, "CPU_LANES", 1)
    one = blur_outputs(channels, g, src, scale)
    for k in one:
        assert np.abs(lanes[k] - one[k]).max() < 1e-6, k
    # the blur did something: foreground values moved, background kept (scaled) its own
    if channels not in ("shade", "shade_ao"):
        s = np.asarray(0.7 if n == 1 else np.linspace(0.5, 1.0, n), np.float32)
        ref = data[..., 0] * s if n == 1 else data * s
        moved = np.abs(one["out"] - ref)
        assert moved[cov].max() > 0.05
        assert np.allclose(moved[~cov], 0.0, atol=1e-6)


@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_irradiance_quadric_equals_zonal_rotation(bands):
    # the quadric against the SH route it replaces: E(n) = C(n) . L with C the clamped cosine rotated to n
    rng = np.random.default_rng(bands)
    light = rng.normal(size=(bands * bands, 3))
    q = np.array(shading.irradiance_quadric(light, bands), np.float64).reshape(3, 10)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ref = np.stack([sh.zonal_rotate_np(sh.clamped_cosine_zonal(bands), d, bands) @ light for d in n])
    x, y, z = n.T
    mono = np.stack([np.ones_like(x), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], axis=1)
    assert np.abs(mono @ q.T - ref).max() < 1e-5 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("lanes", [16, 1])
@pytest.mark.parametrize("bands", [1, 3, 4])
def test_fused_ssao_shading_equals_blur_then_shade(monkeypatch, lanes, bands):
    # one kernel (blur pass 2 + shading through the quadric) against deinterleave, then the
    # zonal-rotation shading of shading.shade_ambient_occlusion
    monkeypatch.setattr(parallel, "CPU_LANES", lanes)
    g, cam = corner_gbuffer()
    rng = np.random.default_rng(11)
    ao = wp.array(rng.uniform(0.0, 1.0, (cam.height, cam.width)).astype(np.float32), device="cpu")
    light = rng.uniform(0.1, 1.0, (bands * bands, 3))
    rgb, out_ao = filtering.deinterleave_shade_ao(ao, g, 0.5, shading.irradiance_quadric(light, bands))
    ref_ao = filtering.deinterleave(ao, g, 0.5)
    ref_rgb = shading.shade_ambient_occlusion(ref_ao, g, light, bands).numpy()
    assert np.abs(out_ao.numpy() - ref_ao.numpy()).max() < 1e-6
    assert np.abs(rgb.numpy() - ref_rgb).max() < 1e-5 * max(1.0, np.abs(ref_rgb).max())
    assert ref_rgb.max() > 0.05 and np.abs(ref_rgb[g.coverage.numpy() == 0]).max() == 0.0


@pytest.mark.parametrize("lanes", [16, 1])
def test_shading_passes_on_a_scene_without_triangles(monkeypatch, lanes):
    # every pixel empty and no albedo to read: black, ao 0, and no read past the empty albedo array
    from warp_sshao.render.raster import rasterize, resolve_gbuffer, upload_scene

    monkeypatch.setattr(parallel, "CPU_LANES", lanes)
    z = np.zeros((0, 3))
    ds = upload_scene(z, z.astype(int), z, z, device="cpu")
    cam = Camera(eye=(0, 1, 3), target=(0, 0, 0), width=37, height=5)
    g = resolve_gbuffer(rasterize(ds, cam), ds)
    zeros = wp.zeros((cam.height, cam.width), dtype=float, device="cpu")
    rgb, ao = filtering.deinterleave_shade_ao(zeros, g, 0.5, shading.irradiance_quadric(np.ones((9, 3)), 3))
    assert not rgb.numpy().any() and not ao.numpy().any()
    lit = wp.zeros((cam.height, cam.width), dtype=wp.vec4, device="cpu")
    rgb, ao = filtering.deinterleave_shade(lit, g, 0.5)
    assert not rgb.numpy().any() and not ao.numpy().any()
