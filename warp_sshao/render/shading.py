"""Shading (paper step 4): diffuse exit radiance = albedo * sum_k shT_k L_k per colour channel, with the
lighting SH L rotated into camera space once per frame (docs/conventions.md). SSAO is shaded the way engines
combine it with SH lighting: albedo * ao * (unshadowed transfer . L). Also the bent normal from shV."""
from __future__ import annotations

import numpy as np
import warp as wp

from ..runtime import buffers
from ..runtime.parallel import ensure_loaded, launch_rows
from ..sh import band_of, clamped_cosine_zonal, fibonacci_sphere, sh_basis_np, sh_dot, sh_zonal_rotate, vec16
from .occlusion.common import K0_INV, light_vectors, zonal_vec4
from .raster import GBuffer, pixel_albedo

wp.set_module_options({"enable_backward": False})  # forward-only kernels: half the compile time


@wp.func(inline=True)
def exit_radiance(prim: int, face_albedo: wp.array(dtype=wp.vec3), e: wp.vec3) -> wp.vec3:
    """albedo * max(e, 0) per colour for the incident-light integral e (shT . L), the albedo read
    through the pixel's triangle id."""
    return wp.cw_mul(pixel_albedo(prim, face_albedo), wp.max(e, wp.vec3(0.0)))


# Unshadowed irradiance E(n) = sum_k C_k(n) L_k, C the clamped cosine / pi rotated to n, as a quadric
# in n: the clamped cosine has no band-3 term (sh.clamped_cosine_zonal: z_3 = 0) and bands 0-2 are
# polynomials of degree <= 2, so for every bands <= 4 E(n) is exactly (per colour) q . (1, x, y, z, xx,
# xy, xz, yy, yz, zz) (Ramamoorthi & Hanrahan 2001, eq. 12). 30 FMAs per pixel instead of the zonal
# rotation's SH evaluation: the fused SSAO shading (filtering.deinterleave_shade_ao) uses it.
Quadric = wp.types.matrix(shape=(3, 10), dtype=wp.float32)


def _quadric_monomials(n: np.ndarray) -> np.ndarray:
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    return np.stack([np.ones_like(x), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], axis=1)


# directions covering the sphere, and the least-squares (minimum-norm) solve onto the monomials there
_QUADRIC_DIRS = fibonacci_sphere(64)
_QUADRIC_MONOMIALS = _quadric_monomials(_QUADRIC_DIRS)
_QUADRIC_PINV = np.linalg.pinv(_QUADRIC_MONOMIALS)


def irradiance_quadric(light_sh: np.ndarray, bands: int) -> Quadric:
    """The (3, 10) quadric of E(n) for the camera-space lighting SH (bands^2, 3), fitted exactly
    (least squares on directions covering the sphere; E lies in the span of the monomials)."""
    l = band_of(bands)
    # the zonal rotation (sh.zonal_rotate_np) of the clamped cosine to every direction at once
    weights = np.sqrt(4 * np.pi / (2 * l + 1)) * clamped_cosine_zonal(bands)[l]
    e = sh_basis_np(_QUADRIC_DIRS, bands) @ (weights[:, None] * np.asarray(light_sh, np.float64)[: len(l)])
    q = _QUADRIC_PINV @ e
    if not np.allclose(_QUADRIC_MONOMIALS @ q, e, rtol=1e-9, atol=1e-9 * max(1.0, float(np.abs(e).max()))):
        raise AssertionError("the irradiance of the lighting SH is not a quadric of n")  # z_3 != 0
    return Quadric(*q.T.astype(np.float32).ravel())


@wp.func(inline=True)
def quadric_channel(q: Quadric, c: int, x: float, y: float, z: float) -> float:
    """E(n) of colour c for n = (x, y, z), on scalars so that pixel lanes keep it in SIMD registers."""
    return (q[c, 0] + q[c, 1] * x + q[c, 2] * y + q[c, 3] * z + q[c, 4] * x * x + q[c, 5] * x * y
            + q[c, 6] * x * z + q[c, 7] * y * y + q[c, 8] * y * z + q[c, 9] * z * z)


@wp.func(inline=True)
def quadric_irradiance(q: Quadric, n: wp.vec3) -> wp.vec3:
    return wp.vec3(quadric_channel(q, 0, n[0], n[1], n[2]), quadric_channel(q, 1, n[0], n[1], n[2]),
                   quadric_channel(q, 2, n[0], n[1], n[2]))


@wp.kernel
def shade_sh_transfer(row0: int, sht: wp.array2d(dtype=vec16), gb_prim: wp.array2d(dtype=wp.int32),
                      face_albedo: wp.array(dtype=wp.vec3),
                      light: wp.array(dtype=wp.vec3), nb: int, out_rgb: wp.array2d(dtype=wp.vec3),
                      out_ao: wp.array2d(dtype=float)):
    r, col = wp.tid()
    row = row0 + r
    t = sht[row, col]
    # sum_k shT_k L_k with the three colours as vector lanes: nb independent-lane FMAs instead of
    # three 16-long dependent dot-product chains
    e = wp.vec3(0.0)
    for k in range(nb):
        e += t[k] * light[k]
    out_rgb[row, col] = exit_radiance(gb_prim[row, col], face_albedo, e)
    out_ao[row, col] = wp.clamp(t[0] * K0_INV, 0.0, 1.0)  # ao = shT_0 / Y0 (docs/conventions.md)


@wp.kernel
def shade_lit(row0: int, lit: wp.array2d(dtype=wp.vec4), gb_prim: wp.array2d(dtype=wp.int32),
              face_albedo: wp.array(dtype=wp.vec3),
              out_rgb: wp.array2d(dtype=wp.vec3), out_ao: wp.array2d(dtype=float)):
    # (filtered shT . L, filtered shT_0 / Y0) from the fused SSSHO kernel: the same clamps as shade_sh_transfer
    r, col = wp.tid()
    row = row0 + r
    v = lit[row, col]
    out_rgb[row, col] = exit_radiance(gb_prim[row, col], face_albedo, wp.vec3(v[0], v[1], v[2]))
    out_ao[row, col] = wp.clamp(v[3], 0.0, 1.0)


@wp.kernel
def shade_ao(row0: int, ao: wp.array2d(dtype=float), gb_position: wp.array2d(dtype=wp.vec3),
             gb_normal: wp.array2d(dtype=wp.vec3), gb_prim: wp.array2d(dtype=wp.int32),
             face_albedo: wp.array(dtype=wp.vec3),
             light: wp.array(dtype=vec16), open_t: wp.vec4, bands: int, out_rgb: wp.array2d(dtype=wp.vec3)):
    r, col = wp.tid()
    row = row0 + r
    if gb_position[row, col][2] >= 0.0:
        out_rgb[row, col] = wp.vec3(0.0)
        return
    t = sh_zonal_rotate(open_t, gb_normal[row, col], bands)
    nb = bands * bands
    e = wp.vec3(sh_dot(t, light[0], nb), sh_dot(t, light[1], nb), sh_dot(t, light[2], nb))
    out_rgb[row, col] = wp.cw_mul(pixel_albedo(gb_prim[row, col], face_albedo), wp.max(e, wp.vec3(0.0)) * ao[row, col])


@wp.kernel
def bent_normal_from_sh(row0: int, shv: wp.array2d(dtype=vec16), gb_normal: wp.array2d(dtype=wp.vec3),
                        out_bent: wp.array2d(dtype=wp.vec3)):
    # Band 1 of shV is proportional to the mean unoccluded direction (Y1 ~ y, Y2 ~ z, Y3 ~ x).
    r, col = wp.tid()
    row = row0 + r
    v = shv[row, col]
    b = wp.vec3(v[3], v[1], v[2])
    if wp.length(b) > 1.0e-8:
        out_bent[row, col] = wp.normalize(b)
    else:
        out_bent[row, col] = gb_normal[row, col]


def shade_transfer(sht: wp.array, gbuffer: GBuffer, light_sh: np.ndarray, bands: int) -> tuple[wp.array, wp.array]:
    """Exit radiance albedo * (shT . L) per channel, and ao = shT_0 / Y0 of the same (filtered) shT."""
    device = sht.device
    ensure_loaded(__name__, device)
    out = buffers.empty(gbuffer.shape, wp.vec3, device)
    ao = buffers.empty(gbuffer.shape, float, device)
    light = wp.array(np.ascontiguousarray(light_sh, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)
    launch_rows(shade_sh_transfer, gbuffer.shape,
                [sht, gbuffer.prim_index, gbuffer.face_albedo, light, bands * bands, out, ao], device)
    return out, ao


def shade_fused(lit: wp.array, gbuffer: GBuffer) -> tuple[wp.array, wp.array]:
    """Exit radiance and ao from the fused SSSHO output (see ``Frame.fused_light``)."""
    device = lit.device
    ensure_loaded(__name__, device)
    out = buffers.empty(gbuffer.shape, wp.vec3, device)
    ao = buffers.empty(gbuffer.shape, float, device)
    launch_rows(shade_lit, gbuffer.shape, [lit, gbuffer.prim_index, gbuffer.face_albedo, out, ao], device)
    return out, ao


def shade_ambient_occlusion(ao: wp.array, gbuffer: GBuffer, light_sh: np.ndarray, bands: int) -> wp.array:
    device = ao.device
    ensure_loaded(__name__, device)
    out = buffers.empty(gbuffer.shape, wp.vec3, device)
    launch_rows(shade_ao, gbuffer.shape, [ao, gbuffer.position, gbuffer.sh_normal, gbuffer.prim_index,
                                          gbuffer.face_albedo, light_vectors(light_sh, device),
                                          zonal_vec4(clamped_cosine_zonal(bands)),
                                          bands, out], device)
    return out


def bent_normals(shv: wp.array, gbuffer: GBuffer) -> wp.array:
    device = shv.device
    ensure_loaded(__name__, device)
    out = buffers.empty(gbuffer.shape, wp.vec3, device)
    launch_rows(bent_normal_from_sh, gbuffer.shape, [shv, gbuffer.sh_normal, out], device)
    return out


@wp.kernel
def add_radiance(row0: int, direct: wp.array2d(dtype=wp.vec3), indirect: wp.array2d(dtype=wp.vec3),
                 out_rgb: wp.array2d(dtype=wp.vec3)):
    r, col = wp.tid()
    row = row0 + r
    out_rgb[row, col] = direct[row, col] + indirect[row, col]


def with_bounce(direct: wp.array, indirect: wp.array) -> wp.array:
    """R,G,B with one bounce on: the direct light plus the bounce alone (new buffer)."""
    device = direct.device
    ensure_loaded(__name__, device)
    out = buffers.empty(direct.shape, wp.vec3, device)
    launch_rows(add_radiance, direct.shape, [direct, indirect, out], device)
    return out
