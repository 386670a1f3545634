"""The geometry-aware 4x4 blur: the CPU build (16 pixel lanes per thread) against the one-pixel
kernels CUDA runs, for every buffer type it filters and for the pass that shades."""
import numpy as np
import pytest
import warp as wp

from occ_util import corner_scene, gbuffer_for
from warp_sshao import filtering, parallel
from warp_sshao.camera import Camera
from warp_sshao.sh import vec16

TYPES = {1: wp.float32, 3: wp.vec3, 4: wp.vec4, 16: vec16}


def blur_outputs(channels, g, src, scale):
    if channels == "shade":
        rgb, ao = filtering.deinterleave_shade(src, g, 0.5)
        return {"rgb": rgb.numpy(), "ao": ao.numpy()}
    return {"out": filtering.deinterleave(src, g, 0.5, scale).numpy()}


@pytest.mark.parametrize("channels", [1, 3, 4, 16, "shade"])
def test_blur_lanes_equal_one_pixel_kernels(monkeypatch, channels):
    # width 37: a partial lane group; the corner's creases and the background zero some weights
    v, f = corner_scene()
    cam = Camera(eye=(2.2, 1.8, 2.2), target=(0.6, 0.3, 0.6), fov_y_deg=60, width=37, height=23)
    g, _ = gbuffer_for(v, f, cam)
    cov = g.coverage.numpy() > 0
    assert 0.1 < cov.mean() < 0.95
    n = 4 if channels == "shade" else channels
    rng = np.random.default_rng(5)
    data = rng.uniform(0.0, 1.0, (cam.height, cam.width, n)).astype(np.float32)
    dtype = TYPES[n]
    src = wp.array(data[..., 0] if n == 1 else data, dtype=dtype, device="cpu")
    scale = None if channels == "shade" else (0.7 if n == 1 else dtype(*np.linspace(0.5, 1.0, n)))
    lanes = blur_outputs(channels, g, src, scale)
    monkeypatch.setattr(parallel, "CPU_LANES", 1)
    one = blur_outputs(channels, g, src, scale)
    for k in one:
        assert np.abs(lanes[k] - one[k]).max() < 1e-6, k
    # the blur did something: foreground values moved, background kept (scaled) its own
    if channels != "shade":
        s = np.asarray(0.7 if n == 1 else np.linspace(0.5, 1.0, n), np.float32)
        ref = data[..., 0] * s if n == 1 else data * s
        moved = np.abs(one["out"] - ref)
        assert moved[cov].max() > 0.05
        assert np.allclose(moved[~cov], 0.0, atol=1e-6)
