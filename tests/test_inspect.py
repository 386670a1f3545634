"""``warp-sshao inspect``: real off-screen VTK renders of the world-space view, checked in the image."""
from __future__ import annotations

import numpy as np
import pytest

pv = pytest.importorskip("pyvista")

from warp_sshao.cli import main as cli  # noqa: E402
from warp_sshao.errors import InputError  # noqa: E402
from warp_sshao.scene.files import load_scene  # noqa: E402
from warp_sshao.settings import Settings  # noqa: E402
from warp_sshao.viz import inspect as ic  # noqa: E402

pv.OFF_SCREEN = True
WINDOW = (400, 300)
W, H = 96, 72


@pytest.fixture(scope="module")
def data():
    scene = load_scene("figure1", W, H)
    return ic.inspect_data(scene, scene.camera, Settings(samples=8, gt_rays=64, visibility="points"), device="cpu")


@pytest.fixture(scope="module")
def pixels(data):
    """(occluded, open): the covered pixel that both the method and the truth find most occluded (a
    contact region; the most occluded pixel of the truth alone can be one the screen-space method cannot
    see, e.g. under the ring), and an open one (truth and method ao about 1) at a similar distance from the
    overview camera, so that their lobes project at similar scale."""
    cov = data.coverage
    both = np.where(cov, np.maximum(data.gt.ao, data.method.ao), np.inf)
    j, i = np.unravel_index(np.argmin(both), both.shape)
    occluded = (int(i), int(j))
    assert data.gt.ao[j, i] < 0.5 and data.method.ao[j, i] < 0.5
    view_pos = np.asarray(ic.overview_camera(data.camera)[0])
    dist = np.linalg.norm(data.position - view_pos, axis=-1)
    open_mask = cov & (data.gt.ao > 0.99) & (data.method.ao > 0.95)
    assert open_mask.any()
    cand = np.where(open_mask, np.abs(dist - dist[j, i]), np.inf)
    jo, io = np.unravel_index(np.argmin(cand), cand.shape)
    return occluded, (int(io), int(jo))


def shot(data, pix, **kw):
    opts = dict(window_size=WINDOW, off_screen=True, text=False, legend=False)
    opts.update(kw)
    pl = ic.build_plotter(data, pix, **opts)
    try:
        img = np.asarray(pl.screenshot(return_img=True))[..., :3].astype(int)
        return img, pl
    finally:
        pl.close()


def differing(a, b):
    return np.any(np.abs(a - b) > 8, axis=-1)


def dilate(mask, r):
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def screen_of(data, pix, points):
    """Screen coordinates of world points in a plotter set up like `shot` (same camera whatever the layers)."""
    pl = ic.build_plotter(data, pix, window_size=WINDOW, off_screen=True, text=False, legend=False, lobes=False,
                          meshes=False, points=False, frustum=False, image_plane=False, normals=False)
    try:
        pl.render()
        return ic.screen_coords(pl, points)
    finally:
        pl.close()


def lobe_area(data, px, gt: bool):
    """Screen pixels covered by one lobe rendered alone (method's solid, or the truth's as a solid too)."""
    bare = dict(meshes=False, points=False, frustum=False, image_plane=False, normals=False, rays=False)
    if gt:  # draw the truth's coefficients as the solid "method" lobe so both are measured alike
        import dataclasses

        data = dataclasses.replace(data, method=data.gt, gt=None)
    img, _ = shot(data, [px], **bare, gt_lobes=False)
    return int(np.any(np.abs(img - np.array(ic.BACKGROUND) * 255) > 12, axis=-1).sum())


# ----------------------------------------------------------------------------------------------
def test_lobe_geometry(data, pixels):
    """World-space lobes: an open ground pixel's lobe points along the world normal (+Y) and reaches
    lobe_size; the camera -> world conversion of positions and normals is right."""
    occ, opn = pixels
    size = ic.lobe_size(data)
    i, j = opn
    lay = ic.pixel_layers(data, opn, "V")
    p = data.position[j, i]
    for key in ("lobe_method", "lobe_gt"):
        d = np.asarray(lay[key].points) - p
        ext = np.linalg.norm(d, axis=1)
        assert ext.max() == pytest.approx(size, rel=0.08)
        top = d[ext.argmax()] / ext.max()
        assert np.dot(top, data.normal[j, i]) > 0.95
    # positions are world space: the G-buffer point lies on the scene's geometry, in front of the eye
    lo, hi = data.scene.bounds()
    assert np.all(p >= lo - 1e-3) and np.all(p <= hi + 1e-3)
    f = data.camera.basis()[2]
    assert np.dot(p - data.eye, f) > 0


def test_lobes_are_drawn_where_they_project(data, pixels):
    pix = list(pixels)
    with_lobes, _ = shot(data, pix)
    without, _ = shot(data, pix, lobes=False)
    diff = differing(with_lobes, without)
    assert diff.sum() > 30
    lay = [ic.pixel_layers(data, px, "V") for px in pix]
    centres = screen_of(data, pix, [data.position[j, i] for i, j in pix])
    lobe_pts = screen_of(data, pix, np.vstack([np.asarray(lay_px[k].points) for lay_px in lay
                                               for k in ("lobe_method", "lobe_gt")]))
    # every difference lies inside the projected lobes' bounding box (with a small margin) ...
    ys, xs = np.nonzero(diff)
    lo, hi = lobe_pts.min(axis=0) - 3, lobe_pts.max(axis=0) + 3
    assert xs.min() >= lo[0] and xs.max() <= hi[0] and ys.min() >= lo[1] and ys.max() <= hi[1]
    # ... and each lobe centre has differing pixels right around it
    for cx, cy in centres:
        r0, c0 = int(round(cy)), int(round(cx))
        assert diff[max(r0 - 6, 0):r0 + 7, max(c0 - 6, 0):c0 + 7].any()


def test_frustum_is_drawn_along_its_lines(data, pixels):
    pix = [pixels[1]]
    with_f, _ = shot(data, pix, image_plane=False)
    without, _ = shot(data, pix, image_plane=False, frustum=False)
    diff = differing(with_f, without)
    corners = ic.frustum_corners(data.camera, ic.image_plane_depth(data.camera))
    pts = screen_of(data, pix, np.vstack([data.eye[None], corners]))
    segs = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]
    near = dilate(diff, 2)
    hits = total = 0
    for a, b in segs:
        for t in np.linspace(0.05, 0.95, 25):
            x, y = pts[a] + t * (pts[b] - pts[a])
            if 0 <= x < WINDOW[0] and 0 <= y < WINDOW[1]:
                total += 1
                hits += bool(near[int(y), int(x)])
    assert total > 100
    assert hits >= 0.9 * total
    # and nothing else changed: every differing pixel is within 3 px of a frustum segment
    ys, xs = np.nonzero(diff)
    q = np.stack([xs, ys], axis=1).astype(float)
    dmin = np.full(len(q), np.inf)
    for a, b in segs:
        p0, p1 = pts[a], pts[b]
        t = np.clip(((q - p0) @ (p1 - p0)) / max(np.dot(p1 - p0, p1 - p0), 1e-9), 0, 1)
        dmin = np.minimum(dmin, np.linalg.norm(q - (p0 + t[:, None] * (p1 - p0)), axis=1))
    assert np.all(dmin <= 3.0)


def test_occluded_lobe_is_smaller_than_open_lobe(data, pixels):
    occ, opn = pixels
    view_pos = np.asarray(ic.overview_camera(data.camera)[0])
    for kind in ("V", "T"):  # world space: bounding size and enclosed volume
        for key in ("lobe_method", "lobe_gt"):
            m_occ, m_open = (ic.pixel_layers(data, px, kind)[key] for px in (occ, opn))
            diag = [float(np.linalg.norm(np.ptp(np.asarray(m.points), axis=0))) for m in (m_occ, m_open)]
            assert diag[0] < 0.85 * diag[1], (kind, key, diag)
            assert m_occ.volume < 0.5 * m_open.volume, (kind, key)
    # visible screen area of each lobe rendered alone, corrected for its distance from the view
    for gt in (False, True):
        a = {}
        for name, (i, j) in (("occ", occ), ("open", opn)):
            d = np.linalg.norm(data.position[j, i] - view_pos)
            a[name] = lobe_area(data, (i, j), gt) * d * d
        assert a["open"] > 0
        assert a["occ"] < 0.6 * a["open"], (gt, a)


def test_other_layers_render(data, pixels):
    """--lobe T and --color shaded paths, and the picking map (world point -> covered pixel)."""
    img, _ = shot(data, list(pixels), lobe="T", color="shaded", text=True, legend=True)
    assert img.std() > 5
    for i, j in pixels:
        assert ic.pick_pixel(data, data.position[j, i]) == (i, j)
        on_plane = ic.pixel_on_plane(data.camera, (i, j), ic.image_plane_depth(data.camera))
        assert ic.pick_pixel(data, on_plane) == (i, j)
    with pytest.raises(InputError, match="96,0"):
        ic.check_pixels([(96, 0)], data.camera)


def test_click_picks_and_redraws(data, pixels):
    """The interactive path without a window: a click (world point) moves the lobes to the picked pixel."""
    occ, opn = pixels
    pl = ic.build_plotter(data, [occ], window_size=WINDOW, off_screen=True, interactive=True)
    try:
        before = np.asarray(pl.actors["px0_lobe_method"].GetBounds())
        pl._inspect_pick(data.position[opn[1], opn[0]] + 1e-4)
        after = np.asarray(pl.actors["px0_lobe_method"].GetBounds()).reshape(3, 2)
        centre = data.position[opn[1], opn[0]]
        assert np.all(after[:, 0] <= centre + 1e-6) and np.all(after[:, 1] >= centre - 1e-6)
        assert not np.allclose(before, after.ravel())
        pl.screenshot(return_img=True)
    finally:
        pl.close()


def test_methods_without_sh_and_truth_itself():
    scene = load_scene("corner", 48, 36)
    px = (24, 18)
    ssao = ic.inspect_data(scene, scene.camera, Settings(method="ssao", samples=4, gt_rays=16), device="cpu")
    lay = ic.pixel_layers(ssao, px)
    assert "lobe_method" not in lay and "lobe_gt" in lay  # ssao has no SH: the truth's lobe alone
    gt = ic.inspect_data(scene, scene.camera, Settings(method="gt", gt_rays=16), device="cpu")
    assert gt.gt is gt.method
    lay = ic.pixel_layers(gt, px)
    assert "lobe_method" in lay and "lobe_gt" not in lay  # traced once, drawn once
    for d in (ssao, gt):
        img, _ = shot(d, [px], text=True, legend=True)
        assert img.std() > 5
    with pytest.raises(InputError, match="gbuffer"):
        ic.inspect_data(scene, scene.camera, Settings(method="gbuffer"), device="cpu")


def test_cli_screenshot_and_errors(tmp_path, capsys, data):
    from warp_sshao.runtime import parallel

    out = tmp_path / "x.png"
    common = ["--samples", "4", "--gt-rays", "16", "--window-size", "400x300", "--threads", "1", "--device", "cpu"]
    try:
        assert cli.main(["inspect", "figure1", "--pixel", "160,200", "--screenshot", str(out), *common]) == 0
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        from PIL import Image

        assert Image.open(out).size == (400, 300)
        assert not [p for p in tmp_path.iterdir() if p.name != "x.png"]  # no temporary left behind
        capsys.readouterr()

        bad = tmp_path / "bad.png"
        assert cli.main(["inspect", "figure1", "--pixel", "320,10", "--screenshot", str(bad), *common]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "320,10" in err and "outside" in err
        assert not bad.exists()

        jj, ii = np.nonzero(~data.coverage)  # background at the fixture's size
        px = f"{ii[0]},{jj[0]}"
        rc = cli.main(["inspect", "figure1", "--width", str(W), "--height", str(H), "--pixel", px,
                       "--screenshot", str(bad), *common])
        assert rc == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and px in err and "covers" in err
        assert not bad.exists()
    finally:
        parallel.set_threads(None)
