"""The command line's own surface: --version, the top-level help."""
from pathlib import Path

import pytest
import tomllib

import warp_sshao
from warp_sshao.cli.main import COMMANDS, main

ROOT = Path(__file__).resolve().parent.parent


def test_version_single_source(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"warp-sshao {warp_sshao.__version__}"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "warp_sshao.__version__"}


def test_top_level_help_is_whole(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    paragraphs = [p for p in text.split("\n\n") if p.strip()]
    description = " ".join(paragraphs[1].split())
    assert description.endswith("."), description
    for name, (_, helptext) in COMMANDS.items():
        assert any(line.split() == [name, *helptext.split()] for line in text.splitlines()), name


TINY_MODULE = '''
import warp as wp


@wp.kernel
def add_one(out_x: wp.array(dtype=float)):
    i = wp.tid()
    out_x[i] = out_x[i] + 1.0
'''

LOAD_SCRIPT = '''
import sys
import warp as wp
from warp_sshao.runtime import parallel
parallel.quiet_warp()
wp.init()
import tiny_kernels
parallel.on_first_compile(lambda: print("NOTE"))
print("cached before:", parallel.is_compiled("tiny_kernels", "cpu"))
parallel.ensure_loaded("tiny_kernels", "cpu")
parallel.ensure_loaded("tiny_kernels", "cpu")
print("cached after:", parallel.is_compiled("tiny_kernels", "cpu"))
'''


def test_first_compile_is_announced_once_and_only_when_compiling(tmp_path):
    """A fresh kernel cache: the first process compiles the module and says so once; the second
    finds it in the cache and says nothing."""
    import os
    import subprocess
    import sys

    (tmp_path / "tiny_kernels.py").write_text(TINY_MODULE)
    env = {**os.environ, "WARP_CACHE_PATH": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    outs = [subprocess.run([sys.executable, "-c", LOAD_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
            for _ in range(2)]
    for o in outs:
        assert o.returncode == 0, o.stderr
    assert outs[0].stdout.split("\n")[:3] == ["cached before: False", "NOTE", "cached after: True"]
    assert outs[1].stdout.split("\n")[:2] == ["cached before: True", "cached after: True"]


@pytest.mark.parametrize("method,want_sh", [("gbuffer", True), ("ssao", False), ("sshao", False), ("sshao", True)])
def test_render_after_warm_up_loads_no_module(monkeypatch, method, want_sh):
    """pipeline.warm_up compiles and loads every module the frame needs, so the timed render's
    stages contain no compilation or loading."""
    import warp as wp
    from warp._src.context import Module

    from warp_sshao.render.pipeline import render, warm_up
    from warp_sshao.scene.files import load_scene
    from warp_sshao.settings import Settings

    scene = load_scene("figure1")
    cam = scene.camera.with_size(40, 24)
    settings = Settings(method=method, samples=4)
    dscene = warm_up(scene, settings, cam, "cpu", want_sh=want_sh)
    loads = []
    original = Module.load

    def counting_load(self, device, *a, **kw):
        before = len(self.execs)
        out = original(self, device, *a, **kw)
        if len(self.execs) > before:
            loads.append(self.name)
        return out

    monkeypatch.setattr(Module, "load", counting_load)
    render(scene, settings, cam, "cpu", dscene=dscene, want_sh=want_sh)
    wp.synchronize()
    assert loads == []


def test_render_cli_announces_compilation_on_stderr(monkeypatch, tmp_path, capsys):
    from warp_sshao.cli.options import COMPILE_NOTE
    from warp_sshao.runtime import parallel

    monkeypatch.setattr(parallel, "_LOADED", set())  # as in a new process
    monkeypatch.setattr(parallel, "is_compiled", lambda name, device: False)  # as with an empty cache
    args = ["render", "corner", "--method", "gbuffer", "--width", "16", "--height", "12", "--device", "cpu"]
    try:
        assert main([*args, "--out", str(tmp_path / "a.png")]) == 0
        err = capsys.readouterr().err
        assert err.count(COMPILE_NOTE) == 1
        monkeypatch.setattr(parallel, "_LOADED", set())
        assert main([*args, "--quiet", "--out", str(tmp_path / "b.png")]) == 0
        assert COMPILE_NOTE not in capsys.readouterr().err
    finally:
        parallel.on_first_compile(None)


def _tower_obj(path: Path) -> Path:
    """A Z-up tower: a 0.3 x 0.3 x 1.2 box standing on z = 0 (12 triangles)."""
    import trimesh

    m = trimesh.creation.box((0.3, 0.3, 1.2))
    v = m.vertices + (0.0, 0.0, 0.6)
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _render_gbuffer(tmp_path, scene, *extra):
    import json

    import numpy as np

    from warp_sshao.io import read_exr

    out = tmp_path / "g.exr"
    assert main(["render", str(scene), "--method", "gbuffer", "--width", "48", "--height", "36", "--quiet",
                 "--out", str(out), *extra]) == 0
    ch, header = read_exr(out)
    cam = json.loads(str(header["camera"]))
    # camera space -> world: p_world = eye + R^T p_cam (rows of R: right, up, -forward)
    from warp_sshao.scene.camera import Camera

    c = Camera(**cam)
    p_cam = np.stack([ch["position.X"], ch["position.Y"], ch["position.Z"]], -1).astype(np.float64)
    world = p_cam @ c.view_rotation() + np.asarray(c.eye)
    return ch["prim_index"].astype(int), world


def test_bare_mesh_stands_upright_on_a_ground_and_fills_the_frame(tmp_path):
    import numpy as np

    tower = _tower_obj(tmp_path / "tower.obj")
    prim, world = _render_gbuffer(tmp_path, tower, "--up", "z")
    mesh = (prim >= 0) & (prim < 12)
    ground = prim >= 12
    rows, cols = np.nonzero(mesh)
    height, width = rows.max() - rows.min() + 1, cols.max() - cols.min() + 1
    assert height >= 0.75 * 36, height  # fills the frame along its tighter side
    assert height > 2.5 * width, (height, width)  # the file's +Z is up in the image
    assert ground[-1].all()  # the ground runs under it to the bottom of the image
    assert np.allclose(world[ground][:, 1], 0.0, atol=1e-3)  # at the tower's foot (file z = 0 -> y = 0)
    assert (world[mesh][:, 1] > -1e-3).all()  # the tower stands on it
    assert world[mesh][:, 1].max() > 1.1

    prim_y, world_y = _render_gbuffer(tmp_path, tower)  # read as +Y up, the tower lies on its side
    lying = (prim_y >= 0) & (prim_y < 12)
    assert world_y[lying][:, 1].max() < 0.31

    prim_ng, _ = _render_gbuffer(tmp_path, tower, "--up", "z", "--no-ground")
    assert 0 <= prim_ng.max() < 12 and (prim_ng[-1] == -1).all()


def test_up_and_ground_refused_for_a_scene(capsys):
    assert main(["render", "corner", "--up", "z", "--out", "x.png"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bare mesh file only" in err


@pytest.mark.parametrize("extra,noted", [([], True), (["--method", "gtao"], True),
                                         (["--visibility", "points"], False), (["--method", "ssao"], False)])
def test_samples_given_to_a_slice_walk_are_noted(tmp_path, capsys, extra, noted):
    """--samples sets the point estimators' budget; a slice walk renders its slices x steps and says so."""
    out = tmp_path / "s.png"
    assert main(["render", "corner", "--samples", "4", "--width", "32", "--height", "24", *extra, "--out", str(out)]) == 0
    assert out.exists()
    err = capsys.readouterr().err
    assert ("--samples sets the point estimators' budget" in err) == noted, err
    if noted:
        assert "1 x 8 slices x steps (--slices, --steps)" in err


def test_tone_map_keeps_mid_grey_and_exposure_is_in_stops():
    import numpy as np

    from warp_sshao.io import TONE_KNEE, to_display, tonemap

    x = np.linspace(0.0, 50.0, 20001, dtype=np.float32)
    y = tonemap(x)
    assert tonemap(np.float32(0.5)) == np.float32(0.5)  # the docstring's promise
    assert to_display(np.full((1, 1, 3), 0.5, np.float32))[0, 0].tolist() == [188, 188, 188]  # sRGB(0.5)
    below = x <= TONE_KNEE
    assert np.array_equal(y[below], x[below])  # identity up to the knee
    assert (np.diff(y) >= 0).all() and y.max() <= 1.0 and tonemap(np.float32(4.0)) < 1.0
    assert np.isclose(tonemap(np.float32(2.0)), 0.975, atol=1e-3)
    slope = np.diff(y) / np.diff(x)
    assert np.abs(np.diff(slope)).max() < 1e-2  # C1 at the knee: no visible band
    assert tonemap(np.float32(0.25), exposure=1.0) == np.float32(0.5)
    assert tonemap(np.float32(1.0), exposure=-1.0) == np.float32(0.5)


def test_png_background_is_the_sky_and_default_output_names(tmp_path, monkeypatch):
    import json

    import numpy as np
    from PIL import Image

    from warp_sshao.io import read_exr, to_display
    from warp_sshao.scene.files import load_scene

    monkeypatch.chdir(tmp_path)
    # figure1 seen from above its ground, looking up: only sky
    (tmp_path / "cam.json").write_text(json.dumps({"eye": [0, 1, 0], "target": [0, 5, 0], "up": [0, 0, -1],
                                                   "fov_y_deg": 40, "width": 8, "height": 6}))
    common = ["figure1", "--camera", "cam.json", "--samples", "2", "--quiet"]
    assert main(["render", *common]) == 0
    png = np.asarray(Image.open(tmp_path / "out" / "figure1_sshao.png"))
    sky = np.asarray(load_scene("figure1").lighting.sky, np.float32)
    assert (png == to_display(sky[None, None])[0, 0]).all() and png.max() > 0
    assert main(["render", *common, "--method", "ssao", "--out", "x.exr"]) == 0
    ch, _ = read_exr(tmp_path / "x.exr")
    assert (ch["A"] == 0).all() and (ch["R"] == 0).all()  # the EXR keeps radiance 0 off geometry
    assert main(["render", "corner", "--width", "8", "--height", "6", "--samples", "2", "--quiet",
                 "--compare", "ssao,sshao"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["corner_compare.png", "figure1_sshao.png"]


def test_validate_times_the_bench_frame_and_strict_exits_3(tmp_path, monkeypatch, capsys):
    import csv

    import warp_sshao.render.pipeline as pipeline
    import warp_sshao.study.validate as study_validate
    from warp_sshao.study.bench import COST_RATIO_TARGET

    calls = []
    real_render = pipeline.render

    def spy(*a, **kw):
        calls.append(kw.get("want_sh", True))
        return real_render(*a, **kw)

    monkeypatch.setattr(pipeline, "render", spy)
    args = ["validate", "corner", "--width", "16", "--height", "12", "--samples", "4", "--bands", "2",
            "--methods", "ssao,sshao", "--gt-rays", "16", "--repeat", "2", "--quiet", "--workers", "1",
            "--out", str(tmp_path / "v")]  # one worker: the tasks run in this process, where the spy is
    assert main(args) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(open(tmp_path / "v" / "results.csv")))
    screen_rows = [r for r in rows if r["method"] in ("ssao", "sshao")]
    # per row: one render with SH buffers for the errors, then warm-up + 2 timed engine frames
    assert calls.count(False) == 3 * len(screen_rows) and calls.count(True) == len(screen_rows) + 2  # + 2 truths
    assert f"within {COST_RATIO_TARGET}x" in out

    failing = [{"claim": "a claim", "measured": "x", "holds": False}]
    monkeypatch.setattr(study_validate, "evaluate_claims", lambda rows: failing)
    small = ["validate", "corner", "--width", "16", "--height", "12", "--samples", "4", "--bands", "1",
             "--methods", "ssao", "--gt-rays", "16", "--repeat", "1", "--quiet", "--workers", "1", "--out",
             str(tmp_path / "w")]
    assert main(small) == 0  # reported, not failed, without --strict
    capsys.readouterr()
    assert main([*small, "--strict"]) == 3
    assert "1 of 1 claims do not hold" in capsys.readouterr().err


def test_inspect_without_display_or_screenshot_is_an_error(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["inspect", "corner"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no display" in err and "--screenshot FILE.png" in err


def test_inspect_screenshot_prints_no_vtk_warning(tmp_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYVISTA_OFF_SCREEN")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    out = tmp_path / "i.png"
    r = subprocess.run([sys.executable, "-m", "warp_sshao", "inspect", "corner", "--width", "32", "--height", "24",
                        "--samples", "2", "--gt-rays", "4", "--window-size", "64x48", "--screenshot", str(out)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and out.is_file(), r.stderr
    assert r.stderr == "", r.stderr  # no VTK "bad X server connection", no status lines on a pipe


def test_status_lines_on_a_terminal_only(monkeypatch, capsys):
    import sys

    from warp_sshao.cli.options import Status

    status = Status("bench", 2)  # stderr is captured: not a terminal
    status("one")
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    status = Status("bench", 2)
    status("one")
    status("two")
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "warp-sshao bench [1/2] one"
    assert lines[1].startswith("warp-sshao bench [2/2] two (previous step ") and lines[1].endswith(" s)")
    quiet = Status("bench", 2, quiet=True)
    quiet("one")
    assert capsys.readouterr().err == ""


def _cuda_available() -> bool:
    import warp as wp

    return wp.is_cuda_available()


@pytest.mark.skipif(_cuda_available(), reason="this machine has a CUDA device")
@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_cuda_without_gpu_is_one_line(tmp_path, device):
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "warp_sshao", "render", "corner", "--device", device, "--width", "8",
                        "--height", "6", "--out", str(tmp_path / "x.png")], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"warp-sshao: error: --device '{device}': no CUDA device")
    assert not (tmp_path / "x.png").exists()


def test_exr_header_has_typed_attributes(tmp_path):
    import dataclasses
    import json

    import numpy as np
    import OpenEXR

    from warp_sshao.scene.camera import Camera
    from warp_sshao.settings import Settings

    out = tmp_path / "h.exr"
    assert main(["render", "figure1", "--width", "16", "--height", "12", "--samples", "2", "--seed", "3",
                 "--no-range-check", "--quiet", "--out", str(out)]) == 0
    with OpenEXR.File(str(out), separate_channels=True) as f:  # OpenEXR's own reader
        h = dict(f.header())  # the file object owns the header it returns
        pos = np.stack([f.channels()[f"position.{a}"].pixels for a in "XYZ"], -1)
        cov = f.channels()["A"].pixels > 0
    cam = Camera(**json.loads(h["camera"]))  # the string attributes are still there
    assert (h["samples"], h["seed"], h["method"], h["software"]) == ("2", "3", "sshao", "warp_sshao")
    m = h["worldToCamera"]
    assert m.dtype == np.float32 and m.shape == (4, 4)
    eye = np.append(h["cameraEye"], 1.0)
    target = np.append(h["cameraTarget"], 1.0)
    assert np.allclose(eye @ m, [0, 0, 0, 1], atol=1e-5)  # row vectors: p_cam = p_world M
    d = np.linalg.norm(np.subtract(cam.target, cam.eye))
    assert np.allclose(target @ m, [0, 0, -d, 1], atol=1e-5)
    # a pixel's camera-space position maps back to the world point the camera sees
    world = np.c_[pos[cov], np.ones(cov.sum())] @ np.linalg.inv(m.astype(np.float64))
    assert np.allclose(world[:, :3], pos[cov] @ cam.view_rotation() + cam.eye, atol=1e-4)
    assert h["cameraUp"].dtype == np.float32 and h["cameraFovY"] == cam.fov_y_deg
    for f in dataclasses.fields(Settings):
        assert f"settings.{f.name}" in h, f.name
    assert h["settings.samples"] == 2 and h["settings.seed"] == 3 and h["settings.range_check"] == 0
    assert h["settings.distances"] == "volume" and h["settings.radius"] == 0.5
    assert h["softwareVersion"] == warp_sshao.__version__


EXTRA_MODULES = {"pyvista": "inspect", "pxr": "usd", "matplotlib": "study", "skimage": "study",
                 "flip_evaluator": "study", "embreex": "peers"}


def test_render_needs_no_extra(tmp_path, monkeypatch):
    """With every extra's modules unimportable, render still writes PNG and EXR (mesh file too)."""
    import sys

    for name in EXTRA_MODULES:
        monkeypatch.setitem(sys.modules, name, None)  # `import name` raises ImportError
    tower = _tower_obj(tmp_path / "tower.obj")
    for scene, out in (("corner", "a.png"), (str(tower), "b.exr")):
        assert main(["render", scene, "--width", "16", "--height", "12", "--samples", "2", "--quiet",
                     "--out", str(tmp_path / out)]) == 0


@pytest.mark.parametrize("argv, extra", [(["inspect", "corner", "--screenshot", "x.png"], "inspect"),
                                         (["validate", "corner"], "study")])
def test_missing_extra_is_one_line_naming_it(tmp_path, monkeypatch, capsys, argv, extra):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if EXTRA_MODULES.get(name) == extra else real(name, *a))
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"pip install 'warp-sshao[{extra}]'" in err
    assert list(tmp_path.iterdir()) == []


def test_extras_split_the_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"])
    extras = project["optional-dependencies"]
    for package in ("pyvista", "usd-core", "matplotlib", "scikit-image", "flip-evaluator", "embreex"):
        assert package not in core
    assert extras["test"][0] == "warp-sshao[inspect,usd,study,peers]"  # CI's '.[test]' gets everything
    assert set(extras) >= {"inspect", "usd", "study", "peers", "test"}


@pytest.mark.parametrize("method,want_sh", [("sshao", True), ("sshao", False), ("ssao", False), ("ssdo", True)])
def test_render_leaves_the_methods_result_as_sampled(monkeypatch, method, want_sh):
    """The filter and shade passes put their buffers into a new OcclusionResult."""
    import warp_sshao.render.pipeline as pipeline
    from warp_sshao.scene.files import load_scene
    from warp_sshao.settings import Settings

    sampled = []
    real = pipeline.METHODS[method]

    def spy(*a, **kw):
        occ = real(*a, **kw)
        sampled.append((occ, dict(vars(occ))))
        return occ

    monkeypatch.setitem(pipeline.METHODS, method, spy)
    scene = load_scene("corner")
    res = pipeline.render(scene, Settings(method=method, samples=2), scene.camera.with_size(16, 12), "cpu",
                          want_sh=want_sh)
    occ, before = sampled[0]
    assert vars(occ) == before  # not one field rebound
    assert res.occlusion is not occ and res.occlusion.ao is not None
    changed = [k for k in ("ao", "shV", "shT", "lit") if getattr(res.occlusion, k) is not before[k]]
    assert changed  # the filtered buffers are new arrays
