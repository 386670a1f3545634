"""Real spherical harmonics: the project's single source of SH (docs/conventions.md, "Spherical harmonics").

Basis: real, orthonormal SH on the unit sphere, *no* Condon-Shortley phase, coefficient index
k = l(l+1) + m, ``bands`` L means l = 0..L-1 (L^2 coefficients, L = 1..4). With a unit direction
(x, y, z) the basis is the polynomial table of docs/conventions.md; the constants below are its exact values
    K_lm = sqrt((2l+1)/(4 pi) * (l-|m|)!/(l+|m|)!) * (sqrt(2) if m != 0)
times the integer factors of the associated Legendre polynomials, e.g. Y6 = sqrt(5/pi)/4 (3z^2 - 1).

Zonal functions: a function f(w) = h(w . d) symmetric about a unit axis d has, when d = +z, only the
m = 0 coefficients z_l = 2 pi sqrt((2l+1)/(4 pi)) int_{-1}^{1} h(t) P_l(t) dt. Rotated to the axis d its
coefficients are (addition theorem)
    f_k = sqrt(4 pi / (2l+1)) z_l Y_k(d).                                                     (Z)

Rotation: ``rotation_matrix(R, bands)`` maps coefficients c of f to the coefficients of the rotated
function g(w) = f(R^T w). To bring world-space lighting into camera space pass the camera's view
rotation V (rows r, u, -f; world -> camera): L_cam(w_cam) = L_world(V^T w_cam).

Warp ``@wp.func`` helpers come first, then the numpy twins (float64) used on the host and in tests.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp

MAX_BANDS = 4

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time

# Exact normalisation constants of the docs/conventions.md table (its 6-digit values, to full precision).
_K0 = 0.5 * math.sqrt(1.0 / math.pi)  # 0.282095   Y0
_K1 = math.sqrt(3.0 / (4.0 * math.pi))  # 0.488603   Y1..Y3
_K4 = 0.5 * math.sqrt(15.0 / math.pi)  # 1.092548   Y4, Y5, Y7
_K6 = 0.25 * math.sqrt(5.0 / math.pi)  # 0.315392   Y6
_K8 = 0.25 * math.sqrt(15.0 / math.pi)  # 0.546274   Y8
_K9 = 0.25 * math.sqrt(35.0 / (2.0 * math.pi))  # 0.590044   Y9, Y15
_K10 = 0.5 * math.sqrt(105.0 / math.pi)  # 2.890611   Y10
_K11 = 0.25 * math.sqrt(21.0 / (2.0 * math.pi))  # 0.457046   Y11, Y13
_K12 = 0.25 * math.sqrt(7.0 / math.pi)  # 0.373176   Y12
_K14 = 0.25 * math.sqrt(105.0 / math.pi)  # 1.445306   Y14

# sqrt(4 pi / (2l+1)) of formula (Z), per band.
_ZONAL = tuple(math.sqrt(4.0 * math.pi / (2 * l + 1)) for l in range(MAX_BANDS))

vec16 = wp.types.vector(length=16, dtype=wp.float32)

K0 = wp.constant(_K0)
K1 = wp.constant(_K1)
K4 = wp.constant(_K4)
K6 = wp.constant(_K6)
K8 = wp.constant(_K8)
K9 = wp.constant(_K9)
K10 = wp.constant(_K10)
K11 = wp.constant(_K11)
K12 = wp.constant(_K12)
K14 = wp.constant(_K14)
ZONAL0 = wp.constant(_ZONAL[0])
ZONAL1 = wp.constant(_ZONAL[1])
ZONAL2 = wp.constant(_ZONAL[2])
ZONAL3 = wp.constant(_ZONAL[3])


# ----------------------------------------------------------------------------------------------
# Warp functions
# ----------------------------------------------------------------------------------------------
@wp.func(inline=True)
def sh_basis(d: wp.vec3, bands: int) -> vec16:
    """Y_0..Y_{bands^2-1} at the unit direction d (docs/conventions.md table); entries >= bands^2 are 0."""
    x = d[0]
    y = d[1]
    z = d[2]
    r = vec16()
    r[0] = K0
    if bands > 1:
        r[1] = K1 * y
        r[2] = K1 * z
        r[3] = K1 * x
    if bands > 2:
        r[4] = K4 * x * y
        r[5] = K4 * y * z
        r[6] = K6 * (3.0 * z * z - 1.0)
        r[7] = K4 * x * z
        r[8] = K8 * (x * x - y * y)
    if bands > 3:
        z2 = z * z
        r[9] = K9 * y * (3.0 * x * x - y * y)
        r[10] = K10 * x * y * z
        r[11] = K11 * y * (5.0 * z2 - 1.0)
        r[12] = K12 * z * (5.0 * z2 - 3.0)
        r[13] = K11 * x * (5.0 * z2 - 1.0)
        r[14] = K14 * z * (x * x - y * y)
        r[15] = K9 * x * (x * x - 3.0 * y * y)
    return r


@wp.func(inline=True)
def rotated_monomials(f: wp.mat33, t: vec16, bands: int) -> vec16:
    """Monomial sums (``sh_from_monomials``) of directions w = f w_t from the sums t of their
    tangent-frame moments (``tangent_moments_np`` order), for the orthonormal frame f (columns t, b, n).
    Moments of degree d rotate as tensors of order d: m' = f m, S' = f S f^T, T'_abc = f_ai f_bj f_ck T_ijk;
    the moments with a z^2 factor follow from x^2 + y^2 + z^2 = 1."""
    c0 = wp.vec3(f[0, 0], f[1, 0], f[2, 0])
    c1 = wp.vec3(f[0, 1], f[1, 1], f[2, 1])
    c2 = wp.vec3(f[0, 2], f[1, 2], f[2, 2])
    r = vec16()
    r[0] = t[0]
    if bands > 1:
        m = c0 * t[1] + c1 * t[2] + c2 * t[3]
        r[1] = m[1]
        r[2] = m[2]
        r[3] = m[0]
    if bands > 2:
        zz = t[0] - t[4] - t[7]
        # a_i = sum_j S_ij c_j, then S'_ab = sum_i c_i[a] a_i[b]
        a0 = c0 * t[4] + c1 * t[5] + c2 * t[6]
        a1 = c0 * t[5] + c1 * t[7] + c2 * t[8]
        a2 = c0 * t[6] + c1 * t[8] + c2 * zz
        s = wp.outer(c0, a0) + wp.outer(c1, a1) + wp.outer(c2, a2)
        r[4] = s[0, 1]
        r[5] = s[1, 2]
        r[6] = s[2, 2]
        r[7] = s[0, 2]
        r[8] = s[0, 0] - s[1, 1]
    if bands > 3:
        xzz = t[1] - t[9] - t[11]
        yzz = t[2] - t[10] - t[12]
        zzz = t[3] - t[13] - t[15]
        # u_ij = sum_k T_ijk c_k, v_i = sum_j outer(c_j, u_ij), T'_abc = sum_i c_i[a] v_i[b, c]
        u00 = c0 * t[9] + c1 * t[10] + c2 * t[13]
        u01 = c0 * t[10] + c1 * t[11] + c2 * t[14]
        u02 = c0 * t[13] + c1 * t[14] + c2 * xzz
        u11 = c0 * t[11] + c1 * t[12] + c2 * t[15]
        u12 = c0 * t[14] + c1 * t[15] + c2 * yzz
        u22 = c0 * xzz + c1 * yzz + c2 * zzz
        v0 = wp.outer(c0, u00) + wp.outer(c1, u01) + wp.outer(c2, u02)
        v1 = wp.outer(c0, u01) + wp.outer(c1, u11) + wp.outer(c2, u12)
        v2 = wp.outer(c0, u02) + wp.outer(c1, u12) + wp.outer(c2, u22)
        w_xxx = c0[0] * v0[0, 0] + c1[0] * v1[0, 0] + c2[0] * v2[0, 0]
        w_xxy = c0[0] * v0[0, 1] + c1[0] * v1[0, 1] + c2[0] * v2[0, 1]
        w_xxz = c0[0] * v0[0, 2] + c1[0] * v1[0, 2] + c2[0] * v2[0, 2]
        w_xyy = c0[0] * v0[1, 1] + c1[0] * v1[1, 1] + c2[0] * v2[1, 1]
        w_xyz = c0[0] * v0[1, 2] + c1[0] * v1[1, 2] + c2[0] * v2[1, 2]
        w_xzz = c0[0] * v0[2, 2] + c1[0] * v1[2, 2] + c2[0] * v2[2, 2]
        w_yyy = c0[1] * v0[1, 1] + c1[1] * v1[1, 1] + c2[1] * v2[1, 1]
        w_yyz = c0[1] * v0[1, 2] + c1[1] * v1[1, 2] + c2[1] * v2[1, 2]
        w_yzz = c0[1] * v0[2, 2] + c1[1] * v1[2, 2] + c2[1] * v2[2, 2]
        w_zzz = c0[2] * v0[2, 2] + c1[2] * v1[2, 2] + c2[2] * v2[2, 2]
        r[9] = 3.0 * w_xxy - w_yyy
        r[10] = w_xyz
        r[11] = w_yzz
        r[12] = w_zzz
        r[13] = w_xzz
        r[14] = w_xxz - w_yyz
        r[15] = w_xxx - 3.0 * w_xyy
    return r


@wp.func(inline=True)
def sh_from_monomials(m: vec16, bands: int) -> vec16:
    """SH coefficients from sums m of the basis polynomials without their constants, in the order
    1, y, z, x, xy, yz, z^2, xz, x^2-y^2, y(3x^2-y^2), xyz, yz^2, z^3, xz^2, z(x^2-y^2), x(x^2-3y^2): the
    constants, and the lower-order terms of Y6 = K6 (3z^2 - 1), Y11, Y12 and Y13 (m[0] sums the weights)."""
    r = vec16()
    r[0] = K0 * m[0]
    if bands > 1:
        r[1] = K1 * m[1]
        r[2] = K1 * m[2]
        r[3] = K1 * m[3]
    if bands > 2:
        r[4] = K4 * m[4]
        r[5] = K4 * m[5]
        r[6] = K6 * (3.0 * m[6] - m[0])
        r[7] = K4 * m[7]
        r[8] = K8 * m[8]
    if bands > 3:
        r[9] = K9 * m[9]
        r[10] = K10 * m[10]
        r[11] = K11 * (5.0 * m[11] - m[1])
        r[12] = K12 * (5.0 * m[12] - 3.0 * m[2])
        r[13] = K11 * (5.0 * m[13] - m[3])
        r[14] = K14 * m[14]
        r[15] = K9 * m[15]
    return r


@wp.func(inline=True)
def sh_zonal_rotate(z: wp.vec4, d: wp.vec3, bands: int) -> vec16:
    """Coefficients of the function symmetric about unit axis d with zonal coefficients z[l]:
    f_k = sqrt(4 pi/(2l+1)) z_l Y_k(d), formula (Z)."""
    y = sh_basis(d, bands)
    s0 = ZONAL0 * z[0]
    s1 = ZONAL1 * z[1]
    s2 = ZONAL2 * z[2]
    s3 = ZONAL3 * z[3]
    # Unused bands are already 0 in y, so scaling every entry is harmless.
    return vec16(
        s0 * y[0],
        s1 * y[1], s1 * y[2], s1 * y[3],
        s2 * y[4], s2 * y[5], s2 * y[6], s2 * y[7], s2 * y[8],
        s3 * y[9], s3 * y[10], s3 * y[11], s3 * y[12], s3 * y[13], s3 * y[14], s3 * y[15],
    )


@wp.func(inline=True)
def sh_dot(a: vec16, b: vec16, n: int) -> float:
    """sum_{k<n} a_k b_k: by orthonormality, the integral of the product of the two functions."""
    s = float(0.0)
    for k in range(n):
        s += a[k] * b[k]
    return s


# ----------------------------------------------------------------------------------------------
# numpy twins (float64)
# ----------------------------------------------------------------------------------------------
def _check_bands(bands: int) -> int:
    if int(bands) != bands or not 1 <= bands <= MAX_BANDS:
        raise ValueError(f"bands must be an integer in 1..{MAX_BANDS}, got {bands!r}")
    return int(bands)


def band_of(bands: int) -> np.ndarray:
    """(bands^2,) int: the degree l of each coefficient index k = l(l+1)+m."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(_check_bands(bands))])


def sh_basis_np(dirs, bands: int) -> np.ndarray:
    """(N, bands^2) float64 basis at unit directions dirs (N, 3) (not renormalised, like the Warp twin)."""
    bands = _check_bands(bands)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    cols = [np.full_like(x, _K0)]
    if bands > 1:
        cols += [_K1 * y, _K1 * z, _K1 * x]
    if bands > 2:
        cols += [_K4 * x * y, _K4 * y * z, _K6 * (3 * z * z - 1), _K4 * x * z, _K8 * (x * x - y * y)]
    if bands > 3:
        z2 = z * z
        cols += [
            _K9 * y * (3 * x * x - y * y),
            _K10 * x * y * z,
            _K11 * y * (5 * z2 - 1),
            _K12 * z * (5 * z2 - 3),
            _K11 * x * (5 * z2 - 1),
            _K14 * z * (x * x - y * y),
            _K9 * x * (x * x - 3 * y * y),
        ]
    return np.stack(cols, axis=1)


def monomial_matrix_np(bands: int) -> np.ndarray:
    """(bands^2, bands^2) float64 matrix of ``sh_from_monomials``: SH coefficients = M @ monomial sums."""
    bands = _check_bands(bands)
    m = np.diag([_K0, _K1, _K1, _K1, _K4, _K4, 3 * _K6, _K4, _K8,
                 _K9, _K10, 5 * _K11, 5 * _K12, 5 * _K11, _K14, _K9])
    m[6, 0] = -_K6  # Y6 = K6 (3z^2 - 1), Y11..Y13: their lower-order terms
    m[11, 1] = -_K11
    m[12, 2] = -3 * _K12
    m[13, 3] = -_K11
    k = bands * bands
    return m[:k, :k]


def tangent_moments_np(dirs, bands: int) -> np.ndarray:
    """(N, bands^2) float64 moments of directions dirs (N, 3) for ``rotated_monomials``: 1; x, y, z;
    xx, xy, xz, yy, yz; xxx, xxy, xyy, yyy, xxz, xyz, yyz. Those with a z^2 factor are left out: on
    the unit sphere x^2 + y^2 + z^2 = 1 determines them, which leaves exactly bands^2 of them."""
    bands = _check_bands(bands)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    cols = [np.ones_like(x), x, y, z, x * x, x * y, x * z, y * y, y * z,
            x * x * x, x * x * y, x * y * y, y * y * y, x * x * z, x * y * z, y * y * z]
    return np.stack(cols[: bands * bands], axis=1)


def sh_project_np(values, dirs, weights, bands: int) -> np.ndarray:
    """Quadrature projection c_k = sum_i w_i f_i Y_k(w_i) of samples f_i = values (N,) or (N, C) at
    dirs (N, 3) with quadrature weights (N,) (solid angle per sample, e.g. 1/(N pdf) for Monte Carlo).
    Returns (bands^2,) or (bands^2, C)."""
    y = sh_basis_np(dirs, bands)
    v = np.asarray(values, np.float64)
    w = np.asarray(weights, np.float64).reshape(-1)
    return np.einsum("nk,n,n...->k...", y, w, v)


def sh_eval_np(coeffs, dirs, bands: int) -> np.ndarray:
    """f(w_i) = sum_k c_k Y_k(w_i) for coeffs (bands^2,) or (bands^2, C); returns (N,) or (N, C)."""
    c = np.asarray(coeffs, np.float64)
    return np.tensordot(sh_basis_np(dirs, bands), c[: bands * bands], axes=(1, 0))


def zonal_rotate_np(z, axis, bands: int) -> np.ndarray:
    """Formula (Z): coefficients (bands^2, ...) of the function symmetric about ``axis`` (normalised
    here) whose zonal coefficients are z (bands, ...) (trailing axes, e.g. RGB, are carried along)."""
    bands = _check_bands(bands)
    z = np.asarray(z, np.float64)
    a = np.asarray(axis, np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    l = band_of(bands)
    scale = np.sqrt(4 * np.pi / (2 * l + 1)) * sh_basis_np(a[None], bands)[0]
    return scale.reshape((-1,) + (1,) * (z.ndim - 1)) * z[l]


# ----------------------------------------------------------------------------------------------
# Zonal coefficients of common functions (axis +z)
# ----------------------------------------------------------------------------------------------
def _legendre(t: float, lmax: int) -> np.ndarray:
    """P_0(t)..P_lmax(t) by Bonnet's recursion (n+1) P_{n+1} = (2n+1) t P_n - n P_{n-1}."""
    p = np.zeros(lmax + 1)
    p[0] = 1.0
    if lmax >= 1:
        p[1] = t
    for n in range(1, lmax):
        p[n + 1] = ((2 * n + 1) * t * p[n] - n * p[n - 1]) / (n + 1)
    return p


def _zonal_norm(bands: int) -> np.ndarray:
    """2 pi sqrt((2l+1)/(4 pi)): turns int_{-1}^{1} h(t) P_l(t) dt into the zonal coefficient z_l."""
    l = np.arange(bands)
    return 2 * np.pi * np.sqrt((2 * l + 1) / (4 * np.pi))


def clamped_cosine_zonal(bands: int) -> np.ndarray:
    """Zonal coefficients of max(0, cos theta)/pi (the unshadowed diffuse transfer about +z).

    z_l = 2 pi sqrt((2l+1)/(4 pi)) / pi * I_l, I_l = int_0^1 t P_l(t) dt:
      I_0 = 1/2, I_1 = 1/3, odd l > 1: 0, even l >= 2: (-1)^(l/2+1) (l-2)! / (2^l (l/2-1)! (l/2+1)!)
    (Ramamoorthi & Hanrahan 2001, A_l = 2 pi I_l). So z_0 = sqrt(pi)/2/pi = Y0 (ao of an open point is
    z_0 / Y0 = 1), z_1 = sqrt(3/(4 pi)) 2/3, z_2 = sqrt(5/(4 pi))/4, z_3 = 0.
    """
    bands = _check_bands(bands)
    i = np.zeros(bands)
    for l in range(bands):
        if l == 0:
            i[l] = 0.5
        elif l == 1:
            i[l] = 1.0 / 3.0
        elif l % 2 == 0:
            h = l // 2
            i[l] = (-1) ** (h + 1) * math.factorial(l - 2) / (2**l * math.factorial(h - 1) * math.factorial(h + 1))
    return _zonal_norm(bands) * i / np.pi


def cap_zonal(bands: int, half_angle_rad: float) -> np.ndarray:
    """Zonal coefficients of the indicator of the spherical cap {theta <= alpha} about +z:
    z_l = 2 pi sqrt((2l+1)/(4 pi)) int_{cos a}^{1} P_l(t) dt, with the integral 1 - cos a for l = 0 and
    (P_{l-1}(cos a) - P_{l+1}(cos a)) / (2l+1) for l >= 1 (from (2l+1) P_l = P'_{l+1} - P'_{l-1})."""
    bands = _check_bands(bands)
    c = math.cos(float(half_angle_rad))
    p = _legendre(c, bands)
    i = np.empty(bands)
    i[0] = 1.0 - c
    for l in range(1, bands):
        i[l] = (p[l - 1] - p[l + 1]) / (2 * l + 1)
    return _zonal_norm(bands) * i


def hemisphere_zonal(bands: int) -> np.ndarray:
    """Zonal coefficients of the indicator of the upper hemisphere cos theta > 0 (a cap with alpha = pi/2):
    z = (sqrt(pi), sqrt(3 pi)/2, 0, -sqrt(7 pi)/8)."""
    return cap_zonal(bands, 0.5 * math.pi)


def lowpass_factors(bands: int, sigma_rad: float) -> np.ndarray:
    """(bands^2,) per-coefficient factors of the SH-domain Gaussian low-pass (paper step 3, "a Gaussian
    expressed as zonal harmonics").

    We use the spherical heat-kernel Gaussian: convolving with it scales band l by
        g_l = exp(-l (l+1) sigma^2 / 2),
    sigma = angular standard deviation in radians (for small sigma it is the planar Gaussian
    exp(-theta^2/(2 sigma^2)) on the tangent plane). Convolution with a zonal kernel scales each band by
    a constant (Funk-Hecke), so the factor repeats over m. sigma = 0 gives exactly 1.0 everywhere.
    """
    bands = _check_bands(bands)
    s = float(sigma_rad)
    if not math.isfinite(s) or s < 0:
        raise ValueError(f"sigma_rad must be finite and >= 0, got {sigma_rad!r}")
    l = band_of(bands)
    return np.exp(-0.5 * l * (l + 1) * s * s)


# ----------------------------------------------------------------------------------------------
# Rotation
# ----------------------------------------------------------------------------------------------
def fibonacci_sphere(n: int) -> np.ndarray:
    """n well-spread unit directions (Fibonacci lattice), deterministic."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# 64 fixed directions >= 2(2l+1) = 14 for l = 3: the band-l system below is well over-determined.
_ROT_DIRS = fibonacci_sphere(64)


def rotation_matrix(R, bands: int) -> np.ndarray:
    """(bands^2, bands^2) block-diagonal SH rotation M: coefficients c of f map to M c, the coefficients of
    the rotated function g(w) = f(R^T w).

    Each band's space is rotation invariant: Y_l(R w) = M_l Y_l(w) for all w (then
    g_l = int f(u) Y_l(R u) du = M_l c_l). M_l is solved exactly (to rounding) by least squares over the
    fixed directions _ROT_DIRS. For camera-space lighting pass the view rotation (world -> camera).
    """
    bands = _check_bands(bands)
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ValueError("R must be an orthogonal 3x3 matrix")
    return _rotation_matrix(R.tobytes(), bands)


@functools.lru_cache(maxsize=256)
def _rotation_matrix(r_bytes: bytes, bands: int) -> np.ndarray:
    """``rotation_matrix`` of a validated R, cached by its bytes (a frame rotates its lighting once,
    ~150 us), read-only."""
    R = np.frombuffer(r_bytes, np.float64).reshape(3, 3)
    a = sh_basis_np(_ROT_DIRS, bands)  # Y(w_i)
    b = sh_basis_np(_ROT_DIRS @ R.T, bands)  # Y(R w_i)
    m = np.zeros((bands * bands, bands * bands))
    for l in range(bands):
        s = slice(l * l, (l + 1) * (l + 1))
        # b_s = a_s M_l^T  (rows are directions)
        mt, *_ = np.linalg.lstsq(a[:, s], b[:, s], rcond=None)
        m[s, s] = mt.T
    m.setflags(write=False)
    return m


def rotate(coeffs, R) -> np.ndarray:
    """Coefficients (bands^2,) or (bands^2, C) of f -> those of g(w) = f(R^T w) (see rotation_matrix)."""
    c = np.asarray(coeffs, np.float64)
    bands = math.isqrt(c.shape[0])
    if bands * bands != c.shape[0]:
        raise ValueError(f"coefficient count {c.shape[0]} is not a square")
    return np.tensordot(rotation_matrix(R, bands), c, axes=(1, 0))
