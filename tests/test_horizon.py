"""Horizon and bitmask estimators (GTAO, VBAO, SSSHO --visibility) and the point estimator on exact
cases: open plane, floor beside walls and ramps (R infinite: the wedge V = (sin b1 + sin b2) / 2),
a sphere above the horizon (occlusion cos(t) (r/d)^2); lanes and the numpy reference."""
import math

import numpy as np
import pytest

from occ_util import frame_for, gbuffer_for, merge, plane_scene, quad_grid
from warp_sshao import sh
from warp_sshao.render.occlusion import METHODS
from warp_sshao.render.occlusion.horizon import j_np, q_exponents
from warp_sshao.scene.camera import Camera
from warp_sshao.settings import Settings

ESTIMATORS = [("gtao", "points"), ("vbao", "points"), ("sshao", "horizon"), ("sshao", "bitmask"), ("sshao", "points")]


def run(method, visibility, g, frame, **kw):
    return METHODS[method](g, frame, Settings(method=method, visibility=visibility, **kw))


def test_j_table_integrates_the_slice_moments():
    from scipy.integrate import quad
    deg = 4
    th = np.array([-2.9, -0.4, 0.3, 1.7, 3.1])
    got = j_np(deg, th)
    for i, (a, b) in enumerate(q_exponents(deg)):
        for t, g in zip(th, got[:, i]):
            want = quad(lambda u: math.cos(u) ** a * math.sin(u) ** b * abs(math.sin(u)), 0.0, t, points=[0.0])[0]
            assert abs(g - want) < 1e-9, (a, b, t)


@pytest.mark.parametrize("method,visibility", ESTIMATORS)
def test_open_plane_is_exactly_open(method, visibility):
    """Every pixel of an open plane, seen at a grazing angle and off-axis: ao = 1 and, for SSSHO, shT and
    shV the exact clamped-cosine and hemisphere projections (no snapping off the slice plane, slices
    uniform about the view vector, open minus occluded)."""
    v, f = plane_scene()
    cam = Camera(eye=(0.7, 0.35, 2), target=(-1.5, 0, -1), fov_y_deg=70, width=40, height=24)
    g, _ = gbuffer_for(v, f, cam)
    cov = g.coverage.numpy() > 0
    assert 0.3 < cov.mean() < 1.0
    bands = 3
    res = run(method, visibility, g, frame_for(cam, 0.5, bands=bands), bands=bands, samples=16)
    assert np.abs(res.ao.numpy()[cov] - 1.0).max() < 1e-6
    n = g.sh_normal.numpy()[cov][0]
    if method == "sshao":
        want = sh.zonal_rotate_np(sh.clamped_cosine_zonal(bands), n, bands)
        assert np.abs(res.shT.numpy()[cov][:, :9] - want).max() < 1e-5
        want_v = sh.zonal_rotate_np(sh.hemisphere_zonal(bands), n, bands)
        assert np.abs(res.shV.numpy()[cov][:, :9] - want_v).max() < 1e-5
    else:  # the bent normal's shV (band 1): the open hemisphere's
        want_v = sh.zonal_rotate_np(sh.hemisphere_zonal(2), n, 2)
        assert np.abs(res.shV.numpy()[cov][:, :4] - want_v).max() < 1e-5
