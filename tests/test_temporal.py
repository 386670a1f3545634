"""Temporal accumulation: motion vectors against the camera conventions and the animations applied
point by point, the blend against its numpy twin (disocclusion, SH rotation, clamp, 1/n weight),
convergence of a still view, the per-frame pattern, and the render CLI's orbit outputs."""
from __future__ import annotations

import numpy as np
import pytest
from twins.temporal_numpy import blend_np

from warp_sshao import sh
from warp_sshao.cli.main import main
from warp_sshao.io import read_exr
from warp_sshao.render import temporal
from warp_sshao.render.pipeline import render
from warp_sshao.render.temporal import History, motion_vectors
from warp_sshao.scene.camera import orbit_camera
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings

W, H = 32, 24


@pytest.fixture(scope="module")
def dynamic():
    scene = load_scene("dynamic")
    return scene, scene.camera.with_size(W, H)


def _project(cam, x_world):
    """Pixel coordinates (column, row) of world points by docs/conventions.md, and their depth."""
    v = cam.view_matrix()
    xc = x_world @ v[:3, :3].T + v[:3, 3]
    depth = -xc[:, 2]
    ndc_x = xc[:, 0] / depth / (cam.tan_half_fov * cam.aspect)
    ndc_y = xc[:, 1] / depth / cam.tan_half_fov
    return (ndc_x + 1) * 0.5 * cam.width, (1 - ndc_y) * 0.5 * cam.height, depth


def test_motion_vectors_follow_camera_and_animation(dynamic):
    scene, cam = dynamic
    t, t0 = 1.0, 0.9
    c1, c0 = orbit_camera(cam, 0.3), orbit_camera(cam, 0.1)
    r = render(scene, Settings(method="gbuffer"), c1, t=t)
    g = motion_vectors(r.gbuffer, scene, t, c1, t0, c0)
    prim = g.prim_index.numpy()
    cov = prim >= 0
    pos = g.position.numpy()[cov].astype(np.float64)
    inv = np.linalg.inv(c1.view_matrix())
    xw = pos @ inv[:3, :3].T + inv[:3, 3]
    mesh = scene.face_groups()[prim[cov]]
    moved = np.zeros(len(xw), bool)
    for m_i, m in enumerate(scene.meshes):  # undo the pose at t, apply the one at t0
        sel = mesh == m_i
        if m.animation is None or not sel.any():
            continue
        moved |= sel
        a = m.animation.matrix(t0) @ np.linalg.inv(m.animation.matrix(t))
        xw[sel] = xw[sel] @ a[:3, :3].T + a[:3, 3]
    assert moved.any() and (~moved).any()
    col, row, depth = _project(c0, xw)
    jj, ii = np.nonzero(cov)
    want = np.stack([col - (ii + 0.5), row - (jj + 0.5)], -1)
    got = g.motion.numpy()[cov]
    assert np.abs(got - want).max() < 2e-3 * max(1.0, np.abs(want).max())
    assert np.allclose(-g.prev_position.numpy()[cov][:, 2], depth, rtol=1e-4)
    assert np.abs(want[moved] - want[moved].mean(0)).max() > 0.1  # the animation moves pixels apart


def test_reprojected_points_land_on_the_previous_surface(dynamic):
    scene, cam = dynamic
    c1, c0 = orbit_camera(cam, 0.25), orbit_camera(cam, 0.0)
    g0 = render(scene, Settings(method="gbuffer"), c0, t=0.0).gbuffer
    g1 = motion_vectors(render(scene, Settings(method="gbuffer"), c1, t=1 / 24).gbuffer, scene, 1 / 24, c1, 0.0, c0)
    cov = g1.prim_index.numpy() >= 0
    m = g1.motion.numpy()
    jj, ii = np.mgrid[0:H, 0:W]
    qx, qy = np.floor(ii + 0.5 + m[..., 0]).astype(int), np.floor(jj + 0.5 + m[..., 1]).astype(int)
    ok = cov & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H)
    same = g0.prim_index.numpy()[qy[ok], qx[ok]] == g1.prim_index.numpy()[ok]
    d = np.linalg.norm(g0.position.numpy()[qy[ok], qx[ok]] - g1.prev_position.numpy()[ok], axis=1)
    depth = -g1.prev_position.numpy()[ok][:, 2]
    pix = depth * 2 * c0.tan_half_fov / H  # a pixel's footprint at that depth, facing the camera
    assert np.median(d[same] / pix[same]) < 0.75


@pytest.mark.parametrize("method,bands", [("sshao", 3), ("sshao", 2), ("ssao", 1)])
def test_blend_equals_twin(dynamic, method, bands):
    scene, cam = dynamic
    s = Settings(method=method, samples=4, bands=bands)
    fps = 24.0
    poses = [(k / fps, orbit_camera(cam, 0.2 * k)) for k in range(-1, 2)]
    h = History(4)
    h.prime(*poses[0])
    render(scene, s, poses[1][1], t=poses[1][0], history=h)
    name = "shT" if method == "sshao" else "ao"
    prev = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in h.state.items()}
    # this frame's filtered output before the blend: the same frame without a history
    t1, c1 = poses[2]
    r = render(scene, h.frame_settings(s), c1, t=t1)
    occ = r.occlusion
    cur = getattr(occ, name).numpy()
    h.accumulate(occ, r.gbuffer, scene, t1, c1)
    out, count = getattr(occ, name).numpy(), h.state["count"].numpy()
    g = r.gbuffer
    motion = g.motion.numpy()
    motion_vectors(g, scene, t1, c1, *poses[1])  # the previous point and normal the blend derived
    assert np.array_equal(g.motion.numpy(), motion)
    nb = bands * bands
    view = lambda a: a.reshape(*a.shape[:2], -1).astype(np.float64)  # noqa: E731
    rot = sh.rotation_matrix(c1.view_rotation() @ prev["camera"].view_rotation().T, bands) if name == "shT" \
        else np.eye(1)
    want, want_count = blend_np(view(cur), view(prev[name]), prev["count"], prev["position"], prev["normal"],
                                g.position.numpy(), g.motion.numpy(), g.prev_position.numpy(), g.prev_normal.numpy(),
                                rot, nb, 4.0, temporal.PLANE_TOLERANCE, temporal.NORMAL_COS, temporal.MIN_WEIGHT)
    assert np.allclose(view(out), want, atol=2e-5)
    assert np.array_equal(count, want_count)
    cov = g.coverage.numpy() > 0
    rejected = cov & (count == 1)
    assert rejected.any() and (cov & (count == 2)).any()  # disocclusions and reprojected history both
    assert np.array_equal(view(out)[rejected], view(cur)[rejected])


def test_still_frames_blend_without_the_clamp():
    """Nothing moved since the history's frame (the same camera, the same time): the history is exact,
    and the blend leaves out the clamp. The twin without it matches; with it, pixels would move."""
    scene = load_scene("corner")
    cam = scene.camera.with_size(W, H)
    s = Settings(method="ssao", samples=4)
    h = History(16)
    h.prime(0.0, cam)
    for _ in range(8):  # a history smoother than one frame, which the clamp would cut into
        render(scene, s, cam, t=0.0, history=h)
    prev = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in h.state.items()}
    r = render(scene, h.frame_settings(s), cam, t=0.0)
    cur = r.occlusion.ao.numpy()
    h.accumulate(r.occlusion, r.gbuffer, scene, 0.0, cam)
    out = r.occlusion.ao.numpy()
    g = r.gbuffer
    motion_vectors(g, scene, 0.0, cam, 0.0, cam)
    view = lambda a: a.reshape(*a.shape[:2], -1).astype(np.float64)  # noqa: E731
    args = (view(cur), view(prev["ao"]), prev["count"], prev["position"], prev["normal"], g.position.numpy(),
            g.motion.numpy(), g.prev_position.numpy(), g.prev_normal.numpy(), np.eye(1), 1, 16.0,
            temporal.PLANE_TOLERANCE, temporal.NORMAL_COS, temporal.MIN_WEIGHT)
    free, count = blend_np(*args, clamp=False)
    clamped, _ = blend_np(*args)
    assert (count[g.coverage.numpy() > 0] == 9).mean() > 0.9  # the history is taken nearly everywhere
    assert np.allclose(view(out), free, atol=2e-5)
    assert np.abs(view(out) - clamped).max() > 1e-3


@pytest.mark.parametrize("method,bands,want_sh", [("sshao", 3, False), ("sshao", 4, True), ("ssdo", 2, True)])
def test_blend_lane_counts_give_the_same_outputs(dynamic, monkeypatch, method, bands, want_sh):
    """The blend's 16-lane build (CPU) and its one-lane build (the CUDA shape), every other stage the
    same, on an image width (37) that leaves a partial group: the same bits (both builds leave out FP
    contraction)."""
    scene, cam = dynamic
    cam = cam.with_size(37, 19)
    s = Settings(method=method, samples=4, bands=bands)
    h = History(4)
    h.prime(-1 / 24, orbit_camera(cam, -0.2))
    render(scene, s, cam, t=0.0, history=h, want_sh=want_sh)
    state, frame, pose = h.state, h.frame, h._pose
    out = {}
    for lanes in (16, 1):
        monkeypatch.setattr(temporal, "pixel_lanes", lambda _device, n=lanes: n)
        h.state, h.frame, h._pose = state, frame, pose
        r = render(scene, s, orbit_camera(cam, 0.2), t=1 / 24, history=h, want_sh=want_sh)
        out[lanes] = {k: v.numpy().copy() for k, v in h.state.items() if hasattr(v, "numpy")}
        out[lanes].update(motion=r.gbuffer.motion.numpy().copy(), rgb=r.rgb.numpy().copy())
    assert out[16].keys() == out[1].keys()
    for k in out[16]:
        assert np.array_equal(out[16][k], out[1][k]), k
    assert (out[16]["count"] == 2).any() and (out[16]["count"] == 1).any()  # blended and rejected pixels


def test_still_view_converges():
    """Noise-dominated settings (no blur): 16 frames of 4 samples reach the error of one 64-sample frame."""
    scene = load_scene("corner")
    cam = scene.camera.with_size(W, H)
    s = Settings(method="ssao", samples=4, deinterleave=False, gt_rays=64)
    gt = render(scene, s.with_(method="gt"), cam)
    cov, ao_gt = gt.gbuffer.coverage.numpy() > 0, gt.occlusion.ao.numpy()

    def err(r):
        return float(np.sqrt(np.mean((r.occlusion.ao.numpy() - ao_gt)[cov] ** 2)))

    h = History(16)
    for _ in range(16):
        r = render(scene, s, cam, history=h)
    e16, e1, e64 = err(r), err(render(scene, s, cam)), err(render(scene, s.with_(samples=64), cam))
    assert e16 < 0.6 * e1
    assert e16 <= 1.1 * e64


def test_pattern_changes_every_frame():
    h = History(4)
    s = Settings(seed=7)
    seeds = []
    for _ in range(temporal.PATTERN_CYCLE + 1):
        seeds.append(h.frame_settings(s).seed)
        h.frame += 1
    assert seeds[0] == 7 and len(set(seeds[:-1])) == temporal.PATTERN_CYCLE and seeds[-1] == 7


def run(*args):
    from warp_sshao.runtime import parallel

    try:
        return main(list(args))
    finally:
        parallel.set_threads(None)


def test_orbit_frames_are_written_and_reproducible(tmp_path):
    outs = []
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        assert run("render", "dynamic", "--orbit", "3", "--width", "16", "--height", "12", "--samples", "4",
                   "--temporal", "--out", str(tmp_path / d / "f%03d.exr"), "--quiet") == 0
        outs.append(sorted((tmp_path / d).iterdir()))
    assert [p.name for p in outs[0]] == ["f000.exr", "f001.exr", "f002.exr"]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(*outs))
    ch, hdr = read_exr(outs[0][1])
    assert {"motion.X", "motion.Y", "shT.0", "ao"} <= set(ch) and hdr["temporal"] == "4" and hdr["frame"] == "1"
    assert np.abs(ch["motion.X"]).max() > 0.1
    (tmp_path / "p").mkdir()
    assert run("render", "dynamic", "--orbit", "2", "--width", "16", "--height", "12", "--samples", "4",
               "--method", "ssao", "--out", str(tmp_path / "p" / "%d.png"), "--quiet") == 0
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["0.png", "1.png"]


@pytest.mark.parametrize("args,words", [
    (["--temporal"], ["--temporal", "--orbit"]),
    (["--orbit", "2", "--temporal", "--method", "gt"], ["--temporal", "gt"]),
    (["--orbit", "2", "--temporal", "--history", "0"], ["--history", "got 0"]),
    (["--history", "4"], ["--history", "--temporal"]),
    (["--orbit", "2", "--out", "{tmp}/%d%d.exr"], ["integer field"]),
    (["--out", "{tmp}/%03d.exr"], ["needs --orbit"]),
    (["--orbit", "2", "--out", "{tmp}/x.exr"], ["with --orbit", "%03d.exr"]),
])
def test_bad_temporal_inputs(tmp_path, capsys, args, words):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert run("render", "dynamic", "--width", "16", "--height", "12", "--quiet", *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    assert not list(tmp_path.iterdir())


def test_fused_frame_shades_its_blend(dynamic):
    from warp_sshao.render.shading import shade_fused

    scene, cam = dynamic
    h = History(4)
    h.prime(-1 / 24, orbit_camera(cam, -0.2))
    for k in range(2):
        r = render(scene, Settings(samples=4), orbit_camera(cam, 0.2 * k), t=k / 24, history=h, want_sh=False)
    rgb, ao = shade_fused(h.state["lit"], r.gbuffer)
    assert r.occlusion.shT is None and (h.state["count"].numpy() == 2).any()
    assert np.allclose(r.rgb.numpy(), rgb.numpy(), atol=1e-6) and np.allclose(r.occlusion.ao.numpy(), ao.numpy())


def test_validate_temporal_writes_the_study(tmp_path, capsys):
    import csv

    assert run("validate", "--temporal", "--width", "16", "--height", "12", "--frames", "4", "--gt-rays", "8",
               "--out", str(tmp_path), "--quiet") == 0
    rows = list(csv.DictReader(open(tmp_path / "temporal_dynamic.csv")))
    runs = {r["run"] for r in rows if r["case"] == "orbit"}
    assert runs == {"single 1x", "single 4x", "single 16x", *(f"temporal H={h}" for h in (1, 4, 16, 64))}
    assert {float(r["budget"]) for r in rows if r["run"] == "single 4x"} == {4.0}
    assert all(len([r for r in rows if r["run"] == run and r["case"] == "orbit"]) == 4 for run in runs)
    moved = [int(r["moved_pixels"]) for r in rows if r["case"] == "orbit" and r["run"] == "single 1x"]
    assert moved[0] > 0 and max(moved[1:]) > moved[0]  # the trail of the last frames joins the meshes
    assert {int(r["accumulated"]) for r in rows if r["case"] == "still"} == {1, 2, 4, 8, 16, 32, 64}
    assert (tmp_path / "temporal_dynamic.md").read_text().count("| orbit:") == 2
    assert (tmp_path / "temporal_dynamic.png").stat().st_size > 0
    assert capsys.readouterr().out.count("ghosting") == 1


def test_study_budget_scales_what_adds_directions():
    """The temporal study's "k x the budget": the slices of a slice walk (its samples do nothing), else the samples."""
    from warp_sshao.study.temporal import budget_ratio, scaled

    walk = Settings(method="sshao", visibility="bitmask", slices=2, steps=8, samples=4)
    assert (scaled(walk, 4).slices, scaled(walk, 4).samples, scaled(walk, 4).steps) == (8, 4, 8)
    assert scaled(Settings(method="gtao"), 16).slices == 16 and scaled(Settings(method="vbao", slices=8), 16).slices == 64
    assert budget_ratio(scaled(walk, 64), walk) == 32  # capped at 64 slices, and said so
    pts = Settings(method="sshao", visibility="points", samples=4)
    assert (scaled(pts, 4).samples, scaled(pts, 4).slices) == (16, 1)
    assert scaled(Settings(method="ssao", samples=4), 16).samples == 64
