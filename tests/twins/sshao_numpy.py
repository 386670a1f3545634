"""A vectorised numpy implementation of the SSSHO sampling kernel (``sshao.sample_sh_occlusion``):
the same pattern, depth planes, occlusion test and estimators, written independently over whole
images. It is the reference the Warp kernel is tested against and the peer it is timed against
(``tools/peer_numpy.py``), not part of the product."""
from __future__ import annotations

import math

import numpy as np

from warp_sshao.render.occlusion.common import DEPTH_BIAS
from warp_sshao.sh import band_of, clamped_cosine_zonal, hemisphere_zonal, sh_basis_np


def sshao_numpy(position, sh_normal, geo_normal, camera, radius: float, pattern, samples: int, bands: int,
                range_check: bool = True, interleave: bool = True):
    """(ao, shV, shT) for (H, W, 3) camera-space G-buffer arrays; `pattern` is (16, N, 4)."""
    h, w = position.shape[:2]
    nb = bands * bands
    x = position.reshape(-1, 3).astype(np.float64)
    n = sh_normal.reshape(-1, 3).astype(np.float64)
    ng = geo_normal.reshape(-1, 3).astype(np.float64)
    covered = x[:, 2] < 0
    rows, cols = np.divmod(np.arange(h * w), w)
    sets = (rows % 4) * 4 + (cols % 4) if interleave else np.zeros(h * w, int)
    tan_y = math.tan(math.radians(camera.fov_y_deg) / 2)
    tan_x = tan_y * w / h
    sx, sy = w / (2 * tan_x), h / (2 * tan_y)
    bias = DEPTH_BIAS * radius

    # depth planes: 1/depth affine in the screen position (raster.depth_plane)
    npd = np.einsum("ij,ij->i", ng, x)
    safe = np.where(np.abs(npd) < 1e-12, 1.0, npd)
    inv0 = np.where(covered, -1.0 / np.where(covered, x[:, 2], -1.0), 0.0)
    gc = np.where(np.abs(npd) < 1e-12, 0.0, ng[:, 0] * tan_x * 2 / w / safe)
    gr = np.where(np.abs(npd) < 1e-12, 0.0, -ng[:, 1] * tan_y * 2 / h / safe)

    # tangent frames (Duff et al. 2017, as sampling.tangent_frame)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)

    pat = np.asarray(pattern, np.float64)
    cos = pat[..., 2]
    weights = cos / cos.sum(axis=1, keepdims=True)
    occ_v = np.zeros((h * w, nb))
    occ_t = np.zeros((h * w, nb))
    for i in range(samples):
        q = pat[sets, i]
        d = q[:, 0:1] * t + q[:, 1:2] * bt + q[:, 2:3] * n
        s = x + d * (q[:, 3:4] * radius)
        ds = -s[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            fc = 0.5 * w + s[:, 0] / ds * sx
            fr = 0.5 * h - s[:, 1] / ds * sy
        ok = covered & (ds > 0) & (fc >= 0) & (fr >= 0) & (fc < w) & (fr < h)
        ic = np.where(ok, fc, 0).astype(int)
        ir = np.where(ok, fr, 0).astype(int)
        k = ir * w + ic
        ok &= inv0[k] > 0
        with np.errstate(invalid="ignore"):  # NaN where not ok (fc, fr off screen), masked below
            inv = inv0[k] + gc[k] * (fc - ic - 0.5) + gr[k] * (fr - ir - 0.5)
        inv = np.where(inv <= 0, inv0[k], inv)
        with np.errstate(divide="ignore"):
            dg = 1.0 / np.where(ok, inv, 1.0)
        occ = ok & (dg < ds - bias)
        if range_check:
            occ &= (-x[:, 2] - dg) <= radius
        y = sh_basis_np(d[occ], bands)
        occ_v[occ] += y
        occ_t[occ] += y * weights[sets[occ], i][:, None]
    # zonal rotation to every normal at once: f_k = sqrt(4 pi / (2l+1)) z_l Y_k(n)
    lk = band_of(bands)
    yn = sh_basis_np(n, bands) * np.sqrt(4 * math.pi / (2 * lk + 1))
    open_v = yn * hemisphere_zonal(bands)[lk]
    open_t = yn * clamped_cosine_zonal(bands)[lk]
    shv = open_v - occ_v * (2 * math.pi / samples)
    sht = open_t - occ_t
    shv[~covered] = 0
    sht[~covered] = 0
    ao = np.where(covered, np.clip(sht[:, 0] / 0.28209479177387814, 0, 1), 0.0)
    return ao.reshape(h, w), shv.reshape(h, w, nb), sht.reshape(h, w, nb)
