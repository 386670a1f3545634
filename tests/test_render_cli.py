"""The render command end to end: EXR channels and header as docs/conventions.md fixes them, PNG,
--compare, --orbit with an animated scene, --bands 1 equal to AO times the light's average, the summary line."""
import json
from pathlib import Path

import numpy as np
import pytest

from warp_sshao.cli.main import main
from warp_sshao.io import read_exr

SCENES = Path(__file__).resolve().parent.parent / "warp_sshao" / "scenes"


def run(*args):
    from warp_sshao.runtime import parallel

    try:
        return main(list(args))
    finally:
        parallel.set_threads(None)


@pytest.mark.parametrize("method", ["sshao", "ssao", "gbuffer"])
def test_exr_channels_and_header(tmp_path, method):
    out = tmp_path / "r.exr"
    assert run("render", "figure1", "--method", method, "--width", "40", "--height", "30", "--samples", "4",
               "--bands", "2", "--out", str(out), "--quiet") == 0
    ch, hdr = read_exr(out)
    base = {"A", "Z", "prim_index", *(f"{n}.{a}" for n in ("position", "sh_normal", "geo_normal") for a in "XYZ"),
            "albedo.R", "albedo.G", "albedo.B"}
    assert base <= set(ch)
    if method == "sshao":
        assert {"R", "G", "B", "ao", *(f"shV.{k}" for k in range(4)), *(f"shT.{k}" for k in range(4))} <= set(ch)
        assert "shT.4" not in ch
        y0 = 0.28209479177387814
        cov = ch["A"] > 0
        assert np.allclose(ch["ao"][cov], np.clip(ch["shT.0"][cov] / y0, 0, 1), atol=1e-5)
    if method == "ssao":
        assert {"R", "G", "B", "ao"} <= set(ch) and "shT.0" not in ch
    for k in ch:
        assert ch[k].shape == (30, 40) and ch[k].dtype == np.float32
    bg = ch["A"] == 0
    assert bg.any() and (~bg).any()
    assert np.all(ch["Z"][bg] == 0) and np.all(ch["prim_index"][bg] == -1)
    assert np.allclose(ch["Z"][~bg], -ch["position.Z"][~bg])
    cam = json.loads(hdr["camera"])
    assert cam["width"] == 40 and cam["height"] == 30 and set(cam) >= {"eye", "target", "up", "fov_y_deg"}
    assert hdr["method"] == method and hdr["samples"] == "4" and hdr["bands"] == "2"
    assert float(hdr["radius"]) == 0.5 and hdr["seed"] == "0"
    assert not [p for p in tmp_path.iterdir() if p.name != "r.exr"]  # no temp file left


def test_one_band_is_ao_times_light_average(tmp_path):
    from warp_sshao.scene.files import load_scene

    out = tmp_path / "b1.exr"
    assert run("render", "figure1", "--bands", "1", "--width", "32", "--height", "24", "--samples", "8",
               "--out", str(out), "--quiet") == 0
    ch, _ = read_exr(out)
    avg = load_scene("figure1").lighting.average()
    rgb = np.stack([ch["R"], ch["G"], ch["B"]], -1)
    alb = np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], -1)
    want = alb * ch["ao"][..., None] * avg
    assert np.allclose(rgb, want, rtol=1e-4, atol=1e-6)


def test_png_compare_and_orbit(tmp_path):
    from PIL import Image

    png = tmp_path / "a.png"
    assert run("render", "corner", "--width", "32", "--height", "24", "--out", str(png), "--quiet") == 0
    assert Image.open(png).size == (32, 24)
    cmp_ = tmp_path / "cmp.png"
    assert run("render", "figure1", "--compare", "ssao,sshao", "--width", "32", "--height", "24", "--samples", "4",
               "--out", str(cmp_), "--quiet") == 0
    w, h = Image.open(cmp_).size
    assert h == 24 and w > 3 * 32  # two panels and the close-up
    gif = tmp_path / "o.gif"
    assert run("render", str(SCENES / "dynamic.toml"), "--orbit", "3", "--width", "32", "--height", "24",
               "--samples", "4", "--out", str(gif), "--quiet") == 0
    im = Image.open(gif)
    frames = []
    for k in range(im.n_frames):
        im.seek(k)
        frames.append(np.asarray(im.convert("RGB"), np.int32))
    assert len(frames) == 3 and np.abs(frames[0] - frames[1]).max() > 0


def test_animated_mesh_moves_its_shadow():
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import load_scene
    from warp_sshao.settings import Settings

    scene = load_scene(str(SCENES / "dynamic.toml"))
    cam = scene.camera.with_size(48, 36)
    a = render(scene, Settings(samples=8), cam, device="cpu", t=0.0).occlusion.ao.numpy()
    b = render(scene, Settings(samples=8), cam, device="cpu", t=1.0).occlusion.ao.numpy()
    assert np.abs(a - b).max() > 0.2  # the ball moved 90 degrees around the column, with its contact shadow


def test_prim_index_names_the_files_triangles_when_degenerate_ones_are_skipped(tmp_path):
    import trimesh
    from raycast import raycast_camera

    from warp_sshao.scene.camera import load_camera

    # a box whose face list starts and ends with degenerate triangles
    box = trimesh.creation.box((1, 1, 1))
    faces = np.concatenate([[[0, 0, 1]], box.faces[:6], [[2, 3, 3]], box.faces[6:], [[4, 4, 4]]])
    path = tmp_path / "box.obj"
    trimesh.Trimesh(box.vertices, faces, process=False).export(path)
    cam_file = tmp_path / "cam.json"
    cam_file.write_text(json.dumps({"eye": [1.6, 1.3, 2.2], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y_deg": 40,
                                    "width": 40, "height": 30}))
    out = tmp_path / "b.exr"
    assert run("render", str(path), "--camera", str(cam_file), "--method", "gbuffer", "--no-ground", "--out", str(out),
               "--quiet") == 0
    ch, _ = read_exr(out)
    ref, _ = raycast_camera(box.vertices, faces, load_camera(cam_file))
    prim = ch["prim_index"].astype(int)
    assert (ref >= 0).sum() > 100
    assert np.mean(prim == ref) > 0.995


def test_the_summary_names_the_budget_and_the_frames_written(tmp_path, capsys):
    assert run("render", "corner", "--width", "16", "--height", "12", "--out", str(tmp_path / "a.png")) == 0
    assert "1 x 8 slices x steps" in capsys.readouterr().out  # the default slice walk ignores --samples
    assert run("render", "corner", "--width", "16", "--height", "12", "--visibility", "points", "--samples", "4",
               "--out", str(tmp_path / "b.png")) == 0
    assert "4 samples" in capsys.readouterr().out
    assert run("render", "corner", "--orbit", "3", "--width", "16", "--height", "12",
               "--out", str(tmp_path / "f%03d.png")) == 0
    assert f"wrote {tmp_path / 'f000.png'} .. f002.png (3 frames" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.glob("f*.png")) == ["f000.png", "f001.png", "f002.png"]


@pytest.mark.parametrize("kw,timed", [(dict(), True), (dict(method="gtao"), True), (dict(method="vbao"), True),
                                      (dict(exit_layer=False), False), (dict(visibility="horizon"), False),
                                      (dict(visibility="points"), False), (dict(method="ssao"), False)])
def test_the_exit_layer_is_a_stage_of_its_own(kw, timed):
    """Where the occlusion reads the exit layer (the bitmask, gtao) it is made and timed before the
    sampling stage, which then times the kernel alone, as bench does; elsewhere it is never made."""
    from warp_sshao.render.pipeline import render
    from warp_sshao.scene.files import load_scene
    from warp_sshao.settings import Settings

    scene = load_scene("corner")
    r = render(scene, Settings(**kw), scene.camera.with_size(16, 12), device="cpu")
    assert ("exit_layer" in r.timings) == timed
    assert (r.gbuffer._exit is not None) == timed
    stages = list(r.timings)
    if timed:
        assert stages.index("resolve") < stages.index("exit_layer") < stages.index("sample")
