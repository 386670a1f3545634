"""The ray-traced one-bounce truth (``--method gt|reference --indirect``, docs/method.md "Indirect
light") against independent integrations: a numpy quadrature of direct + one bounce for a floor beside
a wall (R infinite, constant white sky), an Embree Monte Carlo twin of the R-bounded definition on a
scene file, exact zeros where nothing can bounce, and the on-screen senders' truth against the full one.
Tolerances are Monte Carlo bounds measured with these seeds (stated at each assert)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from twins.onebounce_numpy import Rectangle, one_bounce_mc, rectangle_two_bounce

from warp_sshao.cli.main import main
from warp_sshao.io import read_exr
from warp_sshao.render.pipeline import render
from warp_sshao.scene.camera import Camera
from warp_sshao.scene.files import Mesh, Scene, load_scene
from warp_sshao.scene.lights import DistantLight, Lighting
from warp_sshao.settings import Settings

WHITE = np.array([0.8, 0.8, 0.8], np.float32)


def plane_mesh(name, corner, u, v, n=2, albedo=WHITE):
    """A corner + s u + t v grid of 2 n^2 triangles, flat normals along the winding (u x v)."""
    t = np.linspace(0.0, 1.0, n + 1)
    a, b = np.meshgrid(t, t)
    verts = np.asarray(corner, float) + a.ravel()[:, None] * np.asarray(u, float) + b.ravel()[:, None] * np.asarray(v, float)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    p, q, r, s = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([p, q, r], 1), np.stack([q, s, r], 1)])
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    return Mesh(name, verts, faces, np.repeat(fn[:, None], 3, axis=1), np.asarray(albedo, np.float32))


def world_points(result) -> np.ndarray:
    cam = result.camera
    return result.gbuffer.position.numpy().astype(np.float64) @ cam.view_rotation() + np.asarray(cam.eye)


FLOOR = Rectangle((0, 0, 0), (2, 0, 0), (0, 0, 2), (0, 1, 0), 0.8)
WALL = Rectangle((0, 0, 0), (0, 2, 0), (0, 0, 2), (1, 0, 0), 0.8)
FW_CAM = Camera(eye=(3.0, 1.8, 3.4), target=(0.6, 0.5, 1.0), fov_y_deg=50, width=24, height=18)


def floor_wall(lighting=None, camera=FW_CAM):
    return Scene(name="floor_wall", meshes=[plane_mesh("floor", (0, 0, 0), (0, 0, 2), (2, 0, 0)),
                                            plane_mesh("wall", (0, 0, 0), (0, 2, 0), (0, 0, 2))],
                 lighting=lighting or Lighting(sky=(1, 1, 1)), camera=camera)


@pytest.mark.parametrize("method", ["gt", "reference"])
def test_floor_wall_two_bounce_matches_quadrature(method):
    """R infinite, sky 1, albedo 0.8: direct and indirect against the quadrature at every pixel more
    than 0.15 from the other plane (floor 75 pixels, wall 94). Measured: direct within 1.5 % per pixel
    (0.1 % mean), indirect mean within 0.8 % (per-pixel MC noise ~5 % at 1024 rays), total within 2.6 %."""
    r = render(floor_wall(), Settings(method=method, indirect="on", gt_rays=1024, radius="inf"), device="cpu")
    cov = r.gbuffer.prim_index.numpy() >= 0
    xw = world_points(r)
    direct, indirect = r.direct.numpy()[..., 0], r.indirect.numpy()[..., 0]
    np.testing.assert_array_equal(r.rgb.numpy(), r.direct.numpy() + r.indirect.numpy())
    for rect, sel in ((FLOOR, cov & (np.abs(xw[..., 1]) < 1e-4) & (xw[..., 0] > 0.15)),
                      (WALL, cov & (np.abs(xw[..., 0]) < 1e-4) & (xw[..., 1] > 0.15))):
        assert sel.sum() >= 40
        qd, qi = rectangle_two_bounce(xw[sel], rect, [FLOOR, WALL])
        assert qi.mean() > 0.1 * qd.mean()  # the bounce is a visible part of the total
        assert np.abs(direct[sel] / qd - 1).max() < 0.03
        assert abs(direct[sel].mean() / qd.mean() - 1) < 0.005
        assert abs(indirect[sel].mean() / qi.mean() - 1) < 0.02  # ~3 sigma of the pixel mean
        assert np.abs((direct[sel] + indirect[sel]) / (qd + qi) - 1).max() < 0.05


def test_lone_plane_has_no_bounce():
    """Nothing within R to hit: the bounce is exactly 0 and the direct light is bit-identical to the
    render without it (the bounce draws from its own random stream)."""
    light = DistantLight(direction=(0.3, 1.0, 0.2), color=(1.0, 0.5, 0.25))
    scene = Scene(name="plane", meshes=[plane_mesh("plane", (-5, 0, -5), (0, 0, 10), (10, 0, 0), n=3)],
                  lighting=Lighting(lights=(light,), sky=(0.2, 0.3, 0.4)), camera=FW_CAM.with_size(16, 12))
    for method in ("gt", "reference"):
        s = Settings(method=method, gt_rays=32, radius=2.0)
        off = render(scene, s, device="cpu")
        on = render(scene, s.with_(indirect="on"), device="cpu")
        assert off.indirect is None and off.direct is None
        assert np.all(on.indirect.numpy() == 0)
        np.testing.assert_array_equal(on.direct.numpy(), off.rgb.numpy())
        np.testing.assert_array_equal(on.rgb.numpy(), off.rgb.numpy())


BOX_OBJ = """# a unit box standing on a 3 x 3 floor
v -1.5 0 -1.5
v 1.5 0 -1.5
v 1.5 0 1.5
v -1.5 0 1.5
v -0.5 0 -0.5
v 0.5 0 -0.5
v 0.5 0 0.5
v -0.5 0 0.5
v -0.5 1 -0.5
v 0.5 1 -0.5
v 0.5 1 0.5
v -0.5 1 0.5
f 1 4 3 2
f 5 6 10 9
f 6 7 11 10
f 7 8 12 11
f 8 5 9 12
f 9 10 11 12
"""


def test_scene_file_matches_embree_twin(tmp_path):
    """Sky radiance 1, albedo 0.8, R = 0.5, a scene file of [[mesh]] file = ..., [sky] and the camera:
    the image mean of R, G, B against the Embree Monte Carlo twin within 3 % (measured: total 0.05 %,
    direct 0.03 %, indirect 0.4 %), and the bounce is a visible part of it (measured 6 % of the total)."""
    (tmp_path / "box.obj").write_text(BOX_OBJ)
    (tmp_path / "box.toml").write_text(
        'name = "box"\n[camera]\neye = [1.3, 0.8, 1.5]\ntarget = [0.2, 0.25, 0.2]\nfov_y_deg = 45\n'
        'width = 32\nheight = 24\n[render]\nradius = 0.5\n[[mesh]]\nfile = "box.obj"\nalbedo = [0.8, 0.8, 0.8]\n'
        '[sky]\ncolor = [1, 1, 1]\n')
    scene = load_scene(str(tmp_path / "box.toml"))
    r = render(scene, Settings(method="reference", indirect="on", gt_rays=128), device="cpu")
    v, f, _n, a = scene.flatten(0.0)
    md, mi = one_bounce_mc(v, f, a, scene.camera, 0.5, rays=256, seed=3)
    cov = r.gbuffer.prim_index.numpy() >= 0
    ours, twin = r.rgb.numpy()[cov].mean(axis=0), (md + mi)[cov].mean(axis=0)
    assert np.all(np.abs(ours / twin - 1) < 0.03), (ours, twin)
    ind_ours, ind_twin = r.indirect.numpy()[cov].mean(axis=0), mi[cov].mean(axis=0)
    assert np.all(np.abs(ind_ours / ind_twin - 1) < 0.05), (ind_ours, ind_twin)
    assert np.all(ind_ours > 0.05 * ours)


def test_onscreen_senders_at_most_full_and_equal_where_all_seen():
    """On-screen senders are a subset of the same traced senders: onscreen <= full at every pixel; where
    every sender within R lies inside the image on a surface the camera sees (the pixels far from the
    image border, the camera looking into the floor-wall corner from outside) they are equal, and a
    camera above the wall's back sees the floor but not the wall's face that lights it."""
    scene = floor_wall(Lighting(lights=(DistantLight(direction=(0.6, 1.0, 0.3), color=(1.0, 0.9, 0.8)),),
                                sky=(0.3, 0.3, 0.35)))
    s = Settings(method="reference", indirect="on", gt_rays=64, radius=0.4)
    cams = {"far": Camera(eye=(4.0, 3.0, 5.0), target=(0.8, 0.6, 1.0), fov_y_deg=30, width=48, height=36),
            "behind": Camera(eye=(-0.05, 3.5, 1.0), target=(0.6, 0.0, 1.0), fov_y_deg=40, width=32, height=24)}
    for name, cam in cams.items():
        full = render(scene, s, camera=cam, device="cpu")
        ons = render(scene, s.with_(indirect="onscreen"), camera=cam, device="cpu")
        fi, oi = full.indirect.numpy(), ons.indirect.numpy()
        np.testing.assert_array_equal(ons.direct.numpy(), full.direct.numpy())
        assert np.all(oi <= fi + 1e-7)
        cov = full.gbuffer.prim_index.numpy() >= 0
        if name == "far":
            # the whole floor and wall are in the image, seen from their lit sides: where the R-ball
            # stays off their outer edges (whose senders may fall between pixel centres) all senders count
            xw = world_points(full)
            inner = cov & np.all(xw < 2.0 - 0.5, axis=2) & (xw[..., 2] > 0.5)
            lit = inner & (fi[..., 0] > 0)
            assert lit.sum() >= 30 and fi[lit].mean() > 0.05 * full.direct.numpy()[lit].mean()
            np.testing.assert_array_equal(oi[inner], fi[inner])
        else:
            assert fi[cov].max() > 0.05 and np.all(oi == 0)


def test_cli_exr_channels_and_bad_method(tmp_path, capsys):
    out = tmp_path / "gt.exr"
    assert main(["render", "corner", "--method", "gt", "--indirect", "--gt-rays", "8", "--width", "16",
                 "--height", "12", "--out", str(out), "--quiet"]) == 0
    ch, _ = read_exr(out)
    for c in "RGB":
        np.testing.assert_allclose(ch[c], ch[f"direct.{c}"] + ch[f"indirect.{c}"], atol=1e-6)
    assert ch["indirect.R"].max() > 0
    capsys.readouterr()
    bad = tmp_path / "bad.exr"
    assert main(["render", "corner", "--method", "ssao", "--indirect", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "indirect" in err[0] and "ssao" in err[0] and not bad.exists()
    assert math.isfinite(ch["R"].sum())


def test_study_error_split_scores():
    """study.indirect on ray-traced stand-ins: the on-screen truth itself scores 0 against it, the
    full truth scores exactly the unseen part, and leaving the bounce out is ratio 1 by definition."""
    from warp_sshao.study.indirect import score, study_scene

    scene = floor_wall(camera=Camera(eye=(1.3, 1.1, 1.6), target=(0.3, 0.3, 1.0), fov_y_deg=45, width=24, height=18))
    base = Settings(method="gt", gt_rays=16, radius=0.5, seed=0)
    rows = study_scene(scene, scene.camera, {"onscreen": base.with_(indirect="onscreen"), "full": base.with_(indirect="on")},
                       16, "cpu")
    ons, full = rows
    assert ons["est_rmse"] == 0.0 and ons["ratio"] == 0.0 and ons["holds"]
    assert full["est_rmse"] == pytest.approx(full["unseen_rmse"]) and full["full_rmse"] == 0.0
    assert ons["unseen_rmse"] > 0 and 0 < ons["onscreen_share"] < ons["indirect_share"] < 0.5
    assert 0 < ons["truth_noise"] < ons["omit_rmse"]
    m = np.ones((2, 2), bool)
    truth = {"mask": m, "onscreen": np.full((2, 2, 3), 0.1), "full": np.full((2, 2, 3), 0.2),
             "onscreen_again": np.full((2, 2, 3), 0.1), "direct": np.full((2, 2, 3), 0.5)}
    none = score(np.zeros((2, 2, 3)), truth)
    assert none["ratio"] == pytest.approx(1.0) and not none["holds"] and none["unseen_rmse"] == pytest.approx(0.1)


def test_validate_indirect_writes_csv_and_section(tmp_path, capsys):
    import csv

    from warp_sshao.runtime import parallel

    out = tmp_path / "val"
    try:
        assert main(["validate", "corner", "--indirect", "--workers", "1", "--out", str(out), "--width", "24", "--height", "16",
                     "--gt-rays", "8", "--methods", "ssao,sshao_bitmask", "--samples", "16", "--fetches", "16",
                     "--bands", "3", "--repeat", "1", "--quiet"]) == 0
        rows = list(csv.DictReader(open(out / "indirect.csv")))
        assert [r["method"] for r in rows] == ["sshao_bitmask"] and float(rows[0]["omit_rmse"]) > 0
        report = (out / "report.md").read_text()
        assert "## Indirect light (one bounce)" in report and "| corner | sshao_bitmask |" in report
        assert "leaving it out" in capsys.readouterr().out
        assert main(["validate", "corner", "--indirect", "--methods", "ssao,gtao", "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--indirect" in err[0] and not (tmp_path / "bad").exists()
        assert main(["validate", "--indirect", "--temporal", "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--temporal" in err[0] and not (tmp_path / "bad").exists()
    finally:
        parallel.set_threads(None)
