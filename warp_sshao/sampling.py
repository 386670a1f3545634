"""Hemisphere warps, tangent frames and the interleaved 4x4 sample pattern.

All warps map u in [0, 1)^2 to directions in a z-up tangent frame (PBRT 4 / Mitsuba conventions, except
that the polar coordinate is taken as z = 1 - u1 so that u1 in [0, 1) gives z in (0, 1], never the
horizon). Each exists as a ``@wp.func`` and as a numpy twin (``_np``, arrays (N, 2) -> (N, 3)).
pdfs are with respect to solid angle.
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

TWO_PI = wp.constant(2.0 * math.pi)
INV_TWO_PI = wp.constant(1.0 / (2.0 * math.pi))
INV_PI = wp.constant(1.0 / math.pi)

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


# ----------------------------------------------------------------------------------------------
# Warp functions
# ----------------------------------------------------------------------------------------------
@wp.func(inline=True)
def square_to_uniform_hemisphere(u: wp.vec2) -> wp.vec3:
    """Uniform on the hemisphere z > 0: z = 1 - u1 is uniform (Archimedes), phi = 2 pi u2."""
    z = 1.0 - u[0]
    r = wp.sqrt(wp.max(0.0, 1.0 - z * z))
    phi = TWO_PI * u[1]
    return wp.vec3(r * wp.cos(phi), r * wp.sin(phi), z)


@wp.func(inline=True)
def square_to_uniform_hemisphere_pdf(v: wp.vec3) -> float:
    """1 / (2 pi) above the tangent plane, 0 below."""
    if v[2] > 0.0:
        return INV_TWO_PI
    return 0.0


@wp.func(inline=True)
def square_to_cosine_hemisphere(u: wp.vec2) -> wp.vec3:
    """Cosine-weighted (Malley): uniform point on the unit disk (r = sqrt(u1)) lifted to z = sqrt(1 - r^2)."""
    r = wp.sqrt(u[0])
    phi = TWO_PI * u[1]
    z = wp.sqrt(wp.max(0.0, 1.0 - u[0]))
    return wp.vec3(r * wp.cos(phi), r * wp.sin(phi), z)


@wp.func(inline=True)
def square_to_cosine_hemisphere_pdf(v: wp.vec3) -> float:
    """cos(theta) / pi above the tangent plane, 0 below."""
    return wp.max(v[2], 0.0) * INV_PI


@wp.func(inline=True)
def square_to_uniform_cone(u: wp.vec2, cos_max: float) -> wp.vec3:
    """Uniform inside the cone theta <= acos(cos_max) about +z (a spherical-cap light): z uniform in
    (cos_max, 1]."""
    z = 1.0 - u[0] * (1.0 - cos_max)
    r = wp.sqrt(wp.max(0.0, 1.0 - z * z))
    phi = TWO_PI * u[1]
    return wp.vec3(r * wp.cos(phi), r * wp.sin(phi), z)


@wp.func(inline=True)
def square_to_uniform_cone_pdf(v: wp.vec3, cos_max: float) -> float:
    """1 / (2 pi (1 - cos_max)) inside the cone, 0 outside."""
    if v[2] >= cos_max:
        return INV_TWO_PI / (1.0 - cos_max)
    return 0.0


@wp.func(inline=True)
def tangent_frame(n: wp.vec3) -> wp.mat33:
    """Orthonormal right-handed frame with columns (t, b, n) for the unit normal n, so that
    world = frame @ local. Branchless construction of Duff et al. 2017, "Building an Orthonormal Basis,
    Revisited" (JCGT 6(1)), listing 3; sign(0) = +1."""
    s = wp.sign(n[2])
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    t = wp.vec3(1.0 + s * n[0] * n[0] * a, s * b, -s * n[0])
    bt = wp.vec3(b, s + n[1] * n[1] * a, -n[1])
    return wp.matrix_from_cols(t, bt, n)


# ----------------------------------------------------------------------------------------------
# numpy twins
# ----------------------------------------------------------------------------------------------
def _u2(u) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, np.float64).reshape(-1, 2)
    return u[:, 0], u[:, 1]


def _polar(z: np.ndarray, phi: np.ndarray) -> np.ndarray:
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def square_to_uniform_hemisphere_np(u) -> np.ndarray:
    u1, u2 = _u2(u)
    return _polar(1.0 - u1, 2 * np.pi * u2)


def square_to_uniform_hemisphere_pdf_np(v) -> np.ndarray:
    v = np.asarray(v, np.float64).reshape(-1, 3)
    return np.where(v[:, 2] > 0, 1.0 / (2 * np.pi), 0.0)


def square_to_cosine_hemisphere_np(u) -> np.ndarray:
    u1, u2 = _u2(u)
    r = np.sqrt(u1)
    phi = 2 * np.pi * u2
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u1))], axis=1)


def square_to_cosine_hemisphere_pdf_np(v) -> np.ndarray:
    v = np.asarray(v, np.float64).reshape(-1, 3)
    return np.maximum(v[:, 2], 0.0) / np.pi


def square_to_uniform_cone_np(u, cos_max: float) -> np.ndarray:
    u1, u2 = _u2(u)
    return _polar(1.0 - u1 * (1.0 - cos_max), 2 * np.pi * u2)


def square_to_uniform_cone_pdf_np(v, cos_max: float) -> np.ndarray:
    v = np.asarray(v, np.float64).reshape(-1, 3)
    return np.where(v[:, 2] >= cos_max, 1.0 / (2 * np.pi * (1.0 - cos_max)), 0.0)


def tangent_frame_np(n) -> np.ndarray:
    """Twin of tangent_frame: (3,) -> (3, 3) or (N, 3) -> (N, 3, 3), columns (t, b, n)."""
    n = np.asarray(n, np.float64)
    nn = n.reshape(-1, 3)
    x, y, z = nn[:, 0], nn[:, 1], nn[:, 2]
    s = np.where(z < 0, -1.0, 1.0)  # wp.sign: -1 if x < 0 else 1 (so -0.0 -> +1)
    a = -1.0 / (s + z)
    b = x * y * a
    t = np.stack([1.0 + s * x * x * a, s * b, -s * x], axis=1)
    bt = np.stack([b, s + y * y * a, -y], axis=1)
    f = np.stack([t, bt, nn], axis=2)
    return f[0] if n.ndim == 1 else f


# ----------------------------------------------------------------------------------------------
# Interleaved sample pattern
# ----------------------------------------------------------------------------------------------
PATTERN_SETS = 16  # a 4x4 pixel block; set index s = (row % 4) * 4 + (col % 4)


def coarse_grid(n_samples: int) -> tuple[int, int]:
    """(a, b) with a * b = n_samples, a <= b and a as close to sqrt(n) as possible: the N coarse cells of
    the interleaved pattern are an a x b grid over (u1, u2) (a 1 x N strip grid when N is prime)."""
    n = int(n_samples)
    if n < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples!r}")
    a = math.isqrt(n)
    while n % a:
        a -= 1
    return a, n // a


def interleaved_pattern(n_samples: int, seed: int) -> np.ndarray:
    """Per-pixel-set hemisphere samples for interleaved sampling over a 4x4 pixel block.

    Returns float32 (16, N, 4): for set s = (row % 4) * 4 + (col % 4) and sample i, a tangent-frame unit
    direction (x, y, z), z > 0, drawn from the uniform hemisphere distribution, and a distance fraction
    r in (0, 1] with r = u^(1/3), so that the points r * w are uniform in the hemisphere's volume.

    Stratification of (u1, u2) (then mapped by square_to_uniform_hemisphere): the square is split into
    N coarse cells (an a x b grid, see coarse_grid), each split 4 x 4 into fine cells. Sample i of every
    set lies in coarse cell i; within it, set s takes fine cell perm_i[s] of a seeded permutation of 16,
    jittered uniformly. Hence each set alone is stratified over the N coarse cells, and the union of all
    16 sets is a jittered stratification of the 16N fine cells (one sample per fine cell).
    Distances: each set draws a seeded permutation of the N strata of u, jittered, u in (0, 1].
    Deterministic for a given seed (numpy default_rng(seed)).

    Estimator weights (uniform hemisphere pdf 1/(2 pi)), with V_i the visibility of sample i:
        shV_k ~= (2 pi / N) sum_i V_i Y_k(w_i),   shT_k ~= (2 / N) sum_i V_i cos(theta_i) Y_k(w_i).
    """
    n = int(n_samples)
    a, b = coarse_grid(n)
    rng = np.random.default_rng(seed)
    # Fine cell (fx, fy) in 0..3 of each coarse cell, per set: a permutation of 16 per coarse cell.
    fine = np.argsort(rng.random((n, PATTERN_SETS)), axis=1).T  # (16, N), each column a permutation
    fx, fy = fine % 4, fine // 4
    cell = np.arange(n)
    cx, cy = cell % a, cell // a  # coarse cell i -> (column along u1, row along u2)
    jit = rng.random((PATTERN_SETS, n, 2))
    u1 = (4 * cx + fx + jit[..., 0]) / (4 * a)
    u2 = (4 * cy + fy + jit[..., 1]) / (4 * b)
    dirs = square_to_uniform_hemisphere_np(np.stack([u1, u2], -1).reshape(-1, 2)).reshape(PATTERN_SETS, n, 3)
    # Distances: stratum perm_s[i] of N, u = (stratum + 1 - jitter) / N in (0, 1].
    strata = np.argsort(rng.random((PATTERN_SETS, n)), axis=1)
    u = (strata + 1.0 - rng.random((PATTERN_SETS, n))) / n
    out = np.empty((PATTERN_SETS, n, 4), np.float32)
    out[..., :3] = dirs
    out[..., 3] = np.cbrt(u)
    # float32 rounding must not break the z > 0 / unit-length guarantees.
    out[..., 2] = np.maximum(out[..., 2], np.float32(1e-7))
    return out
