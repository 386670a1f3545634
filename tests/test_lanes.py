"""Lane counts chosen per host (``parallel.cpu_lanes``): every lane count gives the same outputs, and a
bad WARP_SSHAO_LANES is one line on stderr with exit 2."""
import numpy as np
import pytest
from occ_util import corner_scene, frame_for, gbuffer_for

from warp_sshao.cli.main import main
from warp_sshao.render.occlusion import METHODS
from warp_sshao.runtime import parallel
from warp_sshao.scene.camera import Camera
from warp_sshao.settings import Settings


def test_isa_and_lanes_of_this_host(monkeypatch):
    assert parallel.HOST_ISA in parallel.ISA_LANES
    monkeypatch.delenv("WARP_SSHAO_LANES", raising=False)
    assert parallel.cpu_lanes() == parallel.ISA_LANES[parallel.HOST_ISA]
    monkeypatch.setenv("WARP_SSHAO_LANES", "8")
    assert parallel.cpu_lanes() == 8 and parallel.pixel_lanes("cpu") == 8
    for lanes in (1, 3, 8, 12, 16, 32):
        b = parallel.register_block(lanes)
        assert lanes % b == 0 and b <= parallel.VECTOR_FLOATS[parallel.HOST_ISA]


def test_slice_walks_interleave_two_vector_bodies_only_where_the_lanes_fill_two_registers():
    floats = parallel.VECTOR_FLOATS[parallel.HOST_ISA]
    assert parallel.interleaved_options(floats) is parallel.SIMD_OPTIONS  # two bodies: a scalar loop
    flags = parallel.interleaved_options(2 * floats)["cpu_compiler_flags"]
    assert "-force-vector-interleave=2" in flags and "interleave=1" not in flags
    assert parallel.interleaved_options(2 * floats)["max_unroll"] == parallel.SIMD_OPTIONS["max_unroll"]


@pytest.mark.parametrize("method,bands,fused", [("ssao", 1, False), ("sshao", 3, True), ("sshao", 4, False),
                                                ("ssdo", 2, False)])
def test_lane_counts_give_the_same_outputs(monkeypatch, method, bands, fused):
    """16, 8 and 1 lanes (the AVX-512, AVX2 and CUDA shapes, all built here) on an image whose width
    (37) leaves partial groups for each, 40 samples (two chunks of SSSHO's mask): each pixel's sums run
    over its samples in the same order whatever the lane count, so the outputs are bit-identical,
    except where FP contraction differs between the vector and the scalar build (then to 1e-6)."""
    v, f = corner_scene()
    cam = Camera(eye=(2.2, 1.8, 2.2), target=(0.6, 0.3, 0.6), fov_y_deg=60, width=37, height=19)
    g, _ = gbuffer_for(v, f, cam)
    rng = np.random.default_rng(7)
    light = rng.uniform(0.0, 1.0, (bands * bands, 3))
    frame = frame_for(cam, 0.5, light_sh=light, bands=bands)
    if fused:
        frame.fused_light, frame.want_shv = light, False
    s = Settings(samples=40, bands=bands, visibility="points")  # the point kernels (horizon: test_horizon)
    out = {}
    for lanes in (16, 8, 1):
        monkeypatch.setattr(parallel, "CPU_LANES", lanes)
        res = METHODS[method](g, frame, s)
        out[lanes] = {k: getattr(res, k).numpy() for k in ("ao", "shV", "shT", "radiance", "lit")
                      if getattr(res, k) is not None}
    assert out[16].keys() == out[8].keys() == out[1].keys()
    for k in out[16]:
        assert np.array_equal(out[16][k], out[8][k]), k
        assert np.abs(out[16][k] - out[1][k]).max() <= 1e-6, k
    occluded = out[16]["lit"][..., 3] if fused else out[16]["ao"]
    cov = g.coverage.numpy() > 0
    assert 0.0 < occluded[cov].min() < 0.9  # some pixels occluded: the moment sums were exercised


@pytest.mark.parametrize("value", ["0", "abc", "65", "-4", "8.5"])
def test_bad_lanes_env_is_one_line(tmp_path, capsys, monkeypatch, value):
    monkeypatch.setenv("WARP_SSHAO_LANES", value)
    out = tmp_path / "x.png"
    assert main(["render", "corner", "--width", "8", "--height", "6", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "WARP_SSHAO_LANES: expected an integer" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
