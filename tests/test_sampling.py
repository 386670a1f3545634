"""Tests of warp_sshao.sampling: warps, pdfs, tangent frames and the interleaved pattern."""

import numpy as np
import pytest
import warp as wp

from warp_sshao import sampling as S

COS_MAX = 0.6


def u_grid(n=128):
    """Midpoints of an n x n grid of the unit square (stratified, so moments converge fast)."""
    g = (np.arange(n) + 0.5) / n
    a, b = np.meshgrid(g, g, indexing="ij")
    return np.stack([a.ravel(), b.ravel()], 1)


# --- pdfs ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["uniform", "cosine", "cone"])
def test_pdf_integrates_to_one(name):
    # The pdfs depend on z only: int pdf dw = 2 pi int_{-1}^{1} pdf(z) dz (midpoint rule).
    n = 200_000
    z = -1 + 2 * (np.arange(n) + 0.5) / n
    v = np.stack([np.sqrt(1 - z**2), np.zeros(n), z], 1)
    pdf = {
        "uniform": S.square_to_uniform_hemisphere_pdf_np(v),
        "cosine": S.square_to_cosine_hemisphere_pdf_np(v),
        "cone": S.square_to_uniform_cone_pdf_np(v, COS_MAX),
    }[name]
    assert 2 * np.pi * pdf.sum() * (2 / n) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize(
    "name, mean_z, mean_z2",
    [("uniform", 1 / 2, 1 / 3), ("cosine", 2 / 3, 1 / 2),
     ("cone", (1 + COS_MAX) / 2, (1 + COS_MAX + COS_MAX**2) / 3)],
)
def test_warps_in_domain_and_distributed(name, mean_z, mean_z2):
    u = u_grid()
    v = {
        "uniform": lambda: S.square_to_uniform_hemisphere_np(u),
        "cosine": lambda: S.square_to_cosine_hemisphere_np(u),
        "cone": lambda: S.square_to_uniform_cone_np(u, COS_MAX),
    }[name]()
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    assert np.all(v[:, 2] > (COS_MAX if name == "cone" else 0.0) - 1e-12)
    assert np.all(v[:, 2] > 0)
    # Moments of z under the stated densities; x, y symmetric.
    assert v[:, 2].mean() == pytest.approx(mean_z, abs=1e-4)
    assert (v[:, 2] ** 2).mean() == pytest.approx(mean_z2, abs=1e-4)
    assert abs(v[:, 0].mean()) < 1e-4 and abs(v[:, 1].mean()) < 1e-4


# --- Warp twins -------------------------------------------------------------------------------
@wp.kernel
def _warp_kernel(u: wp.array(dtype=wp.vec2), n: wp.array(dtype=wp.vec3), cos_max: float,
                 uni: wp.array(dtype=wp.vec3), cosw: wp.array(dtype=wp.vec3), cone: wp.array(dtype=wp.vec3),
                 pdfs: wp.array(dtype=wp.vec3), frames: wp.array(dtype=wp.mat33)):
    tid = wp.tid()
    a = S.square_to_uniform_hemisphere(u[tid])
    b = S.square_to_cosine_hemisphere(u[tid])
    c = S.square_to_uniform_cone(u[tid], cos_max)
    uni[tid] = a
    cosw[tid] = b
    cone[tid] = c
    pdfs[tid] = wp.vec3(S.square_to_uniform_hemisphere_pdf(a), S.square_to_cosine_hemisphere_pdf(b),
                        S.square_to_uniform_cone_pdf(c, cos_max))
    frames[tid] = S.tangent_frame(n[tid])


def edge_normals():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(60, 3))
    special = np.array([[0, 0, 1], [0, 0, -1], [1, 0, -0.0], [1, 0, 0], [0, -1, 0], [1e-4, 0, -1], [0, 1e-4, 1]])
    v = np.concatenate([v, special])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_warp_matches_numpy():
    u = np.random.default_rng(1).random((67, 2))
    n = edge_normals()
    N = len(u)
    outs = [wp.zeros(N, dtype=wp.vec3) for _ in range(4)]
    frames = wp.zeros(N, dtype=wp.mat33)
    wp.launch(_warp_kernel, dim=N, inputs=[wp.array(u, dtype=wp.vec2), wp.array(n, dtype=wp.vec3), COS_MAX,
                                           *outs, frames])
    uni, cosw, cone, pdfs = (o.numpy() for o in outs)
    np.testing.assert_allclose(uni, S.square_to_uniform_hemisphere_np(u), atol=2e-6)
    np.testing.assert_allclose(cosw, S.square_to_cosine_hemisphere_np(u), atol=2e-6)
    np.testing.assert_allclose(cone, S.square_to_uniform_cone_np(u, COS_MAX), atol=2e-6)
    ref_pdf = np.stack([S.square_to_uniform_hemisphere_pdf_np(uni), S.square_to_cosine_hemisphere_pdf_np(cosw),
                        S.square_to_uniform_cone_pdf_np(cone, COS_MAX)], 1)
    np.testing.assert_allclose(pdfs, ref_pdf, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(frames.numpy(), S.tangent_frame_np(n), atol=2e-6)


def test_tangent_frame_orthonormal():
    n = edge_normals()
    f = S.tangent_frame_np(n)
    assert f.shape == (len(n), 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", f, f), np.broadcast_to(np.eye(3), f.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)  # right-handed: t x b = n
    np.testing.assert_allclose(f[:, :, 2], n, atol=0)
    np.testing.assert_allclose(S.tangent_frame_np([0, 0, 1]), np.eye(3), atol=0)


# --- interleaved pattern ------------------------------------------------------------------------
def to_square(p):
    """Invert square_to_uniform_hemisphere: u1 = 1 - z, u2 = phi / (2 pi)."""
    p = p.astype(np.float64)
    return 1.0 - p[..., 2], np.mod(np.arctan2(p[..., 1], p[..., 0]), 2 * np.pi) / (2 * np.pi)


@pytest.mark.parametrize("n", [16, 12, 7, 1])
def test_pattern_basic(n):
    p = S.interleaved_pattern(n, 42)
    assert p.shape == (16, n, 4) and p.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(p[..., :3], axis=-1), 1.0, atol=1e-6)
    assert np.all(p[..., 2] > 0)
    assert np.all((p[..., 3] > 0) & (p[..., 3] <= 1))
    assert np.array_equal(p, S.interleaved_pattern(n, 42))
    assert not np.array_equal(p, S.interleaved_pattern(n, 43))


@pytest.mark.parametrize("n", [16, 12, 7])
def test_pattern_stratification(n):
    p = S.interleaved_pattern(n, 3)
    a, b = S.coarse_grid(n)
    assert a * b == n
    u1, u2 = to_square(p[..., :3])
    # Union of the 16 sets: exactly one sample per fine cell of the (4a) x (4b) grid.
    fine = np.floor(u1 * 4 * a).astype(int) + 4 * a * np.floor(u2 * 4 * b).astype(int)
    assert np.array_equal(np.sort(fine.ravel()), np.arange(16 * n))
    # Each set alone: exactly one sample per coarse cell.
    coarse = np.floor(u1 * a).astype(int) + a * np.floor(u2 * b).astype(int)
    for s in range(16):
        assert np.array_equal(np.sort(coarse[s]), np.arange(n))
    # Distances: u = r^3 takes each of the N strata (k/N, (k+1)/N] once per set.
    strata = np.ceil(p[..., 3].astype(np.float64) ** 3 * n).astype(int) - 1
    for s in range(16):
        assert np.array_equal(np.sort(strata[s]), np.arange(n))


def test_pattern_is_uniform_in_volume():
    # Points r w uniform in the unit half-ball: E[r^3] = 1/2, E[z] (direction) = 1/2.
    p = S.interleaved_pattern(64, 5).reshape(-1, 4).astype(np.float64)
    assert (p[:, 3] ** 3).mean() == pytest.approx(0.5, abs=5e-3)
    assert p[:, 2].mean() == pytest.approx(0.5, abs=5e-3)
