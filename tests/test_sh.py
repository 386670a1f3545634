"""Tests of warp_sshao.sh: basis, zonal functions, low-pass and rotation."""
import math

import numpy as np
import pytest
import warp as wp
from scipy.special import sph_harm_y

from warp_sshao import sh
from warp_sshao.sh import vec16


def sphere_grid(t0=-1.0, t1=1.0, n_t=16, n_phi=32, axis=None):
    """Gauss-Legendre in t = cos(theta) on [t0, t1] x uniform phi: exact for polynomials of degree
    < 2 n_t in t and trigonometric degree < n_phi in phi. Returns (dirs (N,3), weights (N,)) in a frame
    whose +z is ``axis`` (default +z)."""
    x, w = np.polynomial.legendre.leggauss(n_t)
    t = 0.5 * (t1 - t0) * x + 0.5 * (t1 + t0)
    wt = 0.5 * (t1 - t0) * w
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    tt, pp = np.meshgrid(t, phi, indexing="ij")
    s = np.sqrt(1 - tt**2)
    d = np.stack([s * np.cos(pp), s * np.sin(pp), tt], -1).reshape(-1, 3)
    weights = np.repeat(wt, n_phi) * (2 * np.pi / n_phi)
    if axis is not None:
        from warp_sshao.sampling import tangent_frame_np

        d = d @ tangent_frame_np(np.asarray(axis, float) / np.linalg.norm(axis)).T
    return d, weights


def random_dirs(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# --- basis ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_basis_orthonormal(bands):
    d, w = sphere_grid()
    y = sh.sh_basis_np(d, bands)
    assert y.shape == (len(d), bands * bands)
    gram = (y * w[:, None]).T @ y
    np.testing.assert_allclose(gram, np.eye(bands * bands), atol=1e-12)


def test_basis_matches_conventions_table():
    # The 6-digit table of docs/conventions.md, written out literally.
    d = random_dirs(50, 1)
    x, y, z = d.T
    table = np.stack([
        np.full_like(x, 0.282095),
        0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z**2 - 1), 1.092548 * x * z, 0.546274 * (x**2 - y**2),
        0.590044 * y * (3 * x**2 - y**2), 2.890611 * x * y * z, 0.457046 * y * (5 * z**2 - 1),
        0.373176 * z * (5 * z**2 - 3), 0.457046 * x * (5 * z**2 - 1), 1.445306 * z * (x**2 - y**2),
        0.590044 * x * (x**2 - 3 * y**2),
    ], 1)
    np.testing.assert_allclose(sh.sh_basis_np(d, 4), table, atol=5e-6)


def test_basis_matches_scipy():
    """scipy's complex Y_l^m (theta polar, phi azimuth) includes the Condon-Shortley phase (-1)^m.
    Without it, Ytilde_l^m = (-1)^m Y_l^m = N_lm |P_l^m| e^{i m phi} (m >= 0), and the real orthonormal
    basis is Y_l0 = Ytilde_l^0, Y_lm = sqrt(2) Re Ytilde_l^m (m > 0, ~cos m phi),
    Y_l,-m = sqrt(2) Im Ytilde_l^m (m > 0, ~sin m phi); with x = sin th cos phi, y = sin th sin phi."""
    d = random_dirs(200, 2)
    theta = np.arccos(d[:, 2])
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    ref = np.zeros((len(d), 16))
    for l in range(4):
        for m in range(-l, l + 1):
            yt = (-1) ** abs(m) * sph_harm_y(l, abs(m), theta, phi)
            if m == 0:
                v = yt.real
            elif m > 0:
                v = math.sqrt(2) * yt.real
            else:
                v = math.sqrt(2) * yt.imag
            ref[:, l * (l + 1) + m] = v
    np.testing.assert_allclose(sh.sh_basis_np(d, 4), ref, atol=1e-12)


@pytest.mark.parametrize("bad", [0, 5, 2.5])
def test_bands_validated(bad):
    with pytest.raises(ValueError):
        sh.sh_basis_np(np.array([[0.0, 0.0, 1.0]]), bad)


# --- Warp twins -------------------------------------------------------------------------------
@wp.kernel
def _basis_kernel(dirs: wp.array(dtype=wp.vec3), bands: int, z: wp.vec4,
                  basis: wp.array(dtype=vec16), zonal: wp.array(dtype=vec16), dot: wp.array(dtype=float)):
    tid = wp.tid()
    y = sh.sh_basis(dirs[tid], bands)
    basis[tid] = y
    zonal[tid] = sh.sh_zonal_rotate(z, dirs[tid], bands)
    dot[tid] = sh.sh_dot(y, y, bands * bands)


@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_warp_matches_numpy(bands):
    d = random_dirs(64, 3)
    z = np.array([0.7, -0.4, 0.25, 0.1])
    n = len(d)
    basis = wp.zeros(n, dtype=vec16)
    zonal = wp.zeros(n, dtype=vec16)
    dot = wp.zeros(n, dtype=float)
    wp.launch(_basis_kernel, dim=n, inputs=[wp.array(d, dtype=wp.vec3), bands, wp.vec4(*z), basis, zonal, dot])
    k = bands * bands
    b = basis.numpy()
    np.testing.assert_allclose(b[:, :k], sh.sh_basis_np(d, bands), atol=2e-6)
    assert np.all(b[:, k:] == 0.0)
    zr = zonal.numpy()
    ref = np.stack([sh.zonal_rotate_np(z[:bands], di, bands) for di in d])
    np.testing.assert_allclose(zr[:, :k], ref, atol=2e-6)
    assert np.all(zr[:, k:] == 0.0)
    np.testing.assert_allclose(dot.numpy(), (sh.sh_basis_np(d, bands) ** 2).sum(1), rtol=1e-5)


@wp.kernel
def _rotated_moment_kernel(frames: wp.array(dtype=wp.mat33), moments: wp.array(dtype=vec16), bands: int,
                           out: wp.array(dtype=vec16)):
    i = wp.tid()
    out[i] = sh.sh_from_monomials(sh.rotated_monomials(frames[i], moments[i], bands), bands)


@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_rotated_tangent_moments_equal_basis_sums(bands):
    """What SSSHO accumulates (weighted tangent-frame moments, rotated once per pixel, constants
    applied after the sum) is the weighted basis sum of the rotated directions, for any frame."""
    from warp_sshao.sampling import tangent_frame_np
    d = random_dirs(200, 11)
    w = np.random.default_rng(12).uniform(-1.0, 1.0, len(d))
    normals = random_dirs(5, 13)
    frames = tangent_frame_np(normals)  # (5, 3, 3), columns t, b, n
    k = bands * bands
    m = np.zeros((5, 16))
    m[:, :k] = (sh.tangent_moments_np(d, bands) * w[:, None]).sum(0)
    out = wp.zeros(5, dtype=vec16)
    wp.launch(_rotated_moment_kernel, dim=5, inputs=[wp.array(frames, dtype=wp.mat33), wp.array(m, dtype=vec16),
                                                     bands, out])
    for f, got in zip(frames, out.numpy()):
        ref = (sh.sh_basis_np(d @ f.T, bands) * w[:, None]).sum(0)
        np.testing.assert_allclose(got[:k], ref, atol=2e-5)
        assert np.all(got[k:] == 0.0)


@wp.kernel
def _from_monomials_kernel(m: wp.array(dtype=vec16), bands: int, out: wp.array(dtype=vec16)):
    i = wp.tid()
    out[i] = sh.sh_from_monomials(m[i], bands)


@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_monomial_matrix_is_sh_from_monomials(bands):
    """The host matrix that folds the constants into fused lighting equals the kernel function."""
    k = bands * bands
    m = np.zeros((6, 16))
    m[:, :k] = np.random.default_rng(bands).normal(size=(6, k))
    out = wp.zeros(6, dtype=vec16)
    wp.launch(_from_monomials_kernel, dim=6, inputs=[wp.array(m, dtype=vec16), bands, out])
    np.testing.assert_allclose(out.numpy()[:, :k], m[:, :k] @ sh.monomial_matrix_np(bands).T, atol=1e-5)


# --- project / eval -----------------------------------------------------------------------------
def test_project_eval_roundtrip():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(16, 3))
    d, w = sphere_grid()
    f = sh.sh_eval_np(c, d, 4)
    assert f.shape == (len(d), 3)
    np.testing.assert_allclose(sh.sh_project_np(f, d, w, 4), c, atol=1e-12)
    np.testing.assert_allclose(sh.sh_project_np(f[:, 0], d, w, 4), c[:, 0], atol=1e-12)


# --- zonal functions ----------------------------------------------------------------------------
def test_zonal_rotate_matches_projection():
    rng = np.random.default_rng(5)
    z = rng.normal(size=4)
    axis = random_dirs(1, 6)[0]
    d, w = sphere_grid()
    # f(w) = sum_l z_l sqrt((2l+1)/(4 pi)) P_l(axis . w): the zonal function with coefficients z.
    t = d @ axis
    f = sum(z[l] * math.sqrt((2 * l + 1) / (4 * math.pi)) * np.polynomial.legendre.legval(t, np.eye(4)[l])
            for l in range(4))
    np.testing.assert_allclose(sh.zonal_rotate_np(z, axis, 4), sh.sh_project_np(f, d, w, 4), atol=1e-12)
    # About +z only the m = 0 coefficients survive and equal z.
    zz = sh.zonal_rotate_np(z, [0, 0, 1], 4)
    m0 = [0, 2, 6, 12]
    np.testing.assert_allclose(zz[m0], z, atol=1e-14)
    assert np.allclose(np.delete(zz, m0), 0.0)


def test_clamped_cosine_zonal():
    d, w = sphere_grid(0.0, 1.0)  # the function vanishes on the lower hemisphere
    proj = sh.sh_project_np(d[:, 2] / np.pi, d, w, 4)
    z = sh.clamped_cosine_zonal(4)
    np.testing.assert_allclose(z, proj[[0, 2, 6, 12]], atol=1e-13)
    assert z[0] / sh.sh_basis_np([[0, 0, 1]], 1)[0, 0] == pytest.approx(1.0, abs=1e-14)  # open ao = 1
    assert z[3] == 0.0


@pytest.mark.parametrize("alpha", [0.05, 0.7, math.pi / 2, 2.5])
def test_cap_zonal_matches_projection(alpha):
    d, w = sphere_grid(math.cos(alpha), 1.0)  # indicator = 1 exactly on this region
    proj = sh.sh_project_np(np.ones(len(d)), d, w, 4)
    z = sh.cap_zonal(4, alpha)
    np.testing.assert_allclose(z, proj[[0, 2, 6, 12]], atol=1e-13)
    assert np.allclose(np.delete(proj, [0, 2, 6, 12]), 0.0, atol=1e-13)


def test_hemisphere_zonal_closed_form():
    pi = math.pi
    np.testing.assert_allclose(sh.hemisphere_zonal(4), [math.sqrt(pi), math.sqrt(3 * pi) / 2, 0, -math.sqrt(7 * pi) / 8],
                               atol=1e-14)


def test_lowpass_factors():
    assert np.array_equal(sh.lowpass_factors(4, 0.0), np.ones(16))
    g = sh.lowpass_factors(4, 0.3)
    per_band = [g[l * l:(l + 1) ** 2] for l in range(4)]
    for l, b in enumerate(per_band):
        np.testing.assert_allclose(b, math.exp(-0.5 * l * (l + 1) * 0.09), rtol=1e-14)
    assert all(per_band[l][0] > per_band[l + 1][0] for l in range(3))
    with pytest.raises(ValueError):
        sh.lowpass_factors(4, -0.1)


# --- rotation -----------------------------------------------------------------------------------
def test_rotation_preserves_norm_and_is_orthogonal():
    R = random_rotation(7)
    m = sh.rotation_matrix(R, 4)
    np.testing.assert_allclose(m @ m.T, np.eye(16), atol=1e-12)
    c = np.random.default_rng(8).normal(size=16)
    assert np.linalg.norm(sh.rotate(c, R)) == pytest.approx(np.linalg.norm(c), rel=1e-12)
    # Blocks do not mix bands.
    l = sh.band_of(4)
    assert np.all(m[l[:, None] != l[None, :]] == 0.0)


def test_rotation_matches_reprojection():
    R = random_rotation(9)
    c = np.random.default_rng(10).normal(size=(16, 3))
    d, w = sphere_grid()
    g = sh.sh_eval_np(c, d @ R, 4)  # g(w) = f(R^T w); rows: (R^T w)^T = w^T R
    np.testing.assert_allclose(sh.rotate(c, R), sh.sh_project_np(g, d, w, 4), atol=1e-11)


def test_rotation_sense_and_camera_convention():
    # 90 degrees about +z takes +x to +y: the function "x" (Y3) becomes "y" (Y1).
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    c = np.zeros(4)
    c[3] = 1.0
    np.testing.assert_allclose(sh.rotate(c, Rz), [0, 1, 0, 0], atol=1e-14)
    # World lighting rotated by the view rotation V, evaluated at V w, equals world lighting at w.
    V = random_rotation(11)
    L = np.random.default_rng(12).normal(size=(9, 3))
    w = random_dirs(20, 13)
    np.testing.assert_allclose(sh.sh_eval_np(sh.rotate(L, V), w @ V.T, 3), sh.sh_eval_np(L, w, 3), atol=1e-12)
    # Composition: M(R1 R2) = M(R1) M(R2).
    R1, R2 = random_rotation(14), random_rotation(15)
    np.testing.assert_allclose(sh.rotation_matrix(R1 @ R2, 4), sh.rotation_matrix(R1, 4) @ sh.rotation_matrix(R2, 4),
                               atol=1e-12)


def test_cached_rotation_matrix_is_read_only_and_per_rotation():
    from scipy.spatial.transform import Rotation
    r1, r2 = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix(), Rotation.from_euler("y", 0.4).as_matrix()
    m1, m2 = sh.rotation_matrix(r1, 3), sh.rotation_matrix(r2, 3)
    with pytest.raises(ValueError):
        m1[0, 0] = 2.0
    assert not np.allclose(m1, m2)
    # the rotated function's coefficients at a direction: g(w) = f(R^T w)
    c = np.arange(9, dtype=float) / 9.0
    w = np.array([[0.3, 0.5, -0.81]]) / np.linalg.norm([0.3, 0.5, -0.81])
    assert np.allclose(sh.sh_basis_np(w, 3) @ (m1 @ c), sh.sh_basis_np(w @ r1, 3) @ c, atol=1e-9)
