"""Bad inputs through the real CLI (``python -m warp_sshao``): exit code 2, exactly one line on stderr
naming the problem, no traceback, and no output (nor temporary) file left behind. Plus the renders
that look like errors but are not (camera inside geometry, scene behind the camera, empty view) and
bit-identical output for identical inputs."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

TINY = ["--width", "16", "--height", "12", "--quiet"]
OUT_DIR = "outdir"
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
ROOT_REASON = "running as root: permission bits do not stop root, so this input is not bad for root"

GOOD_CAMERA = {"eye": [0, 1, 3], "target": [0, 0.5, 0], "up": [0, 1, 0], "fov_y_deg": 45, "width": 16, "height": 12}


def run_cli(args, cwd, timeout=120):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "warp_sshao", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=env)


# --- input makers: each writes its files into the tmp dir and returns the CLI arguments ----------------
def _write(tmp: Path, name: str, data: str | bytes) -> str:
    p = tmp / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return name


def _obj(verts, faces) -> str:
    return "".join(f"v {x} {y} {z}\n" for x, y, z in verts) + "".join(f"f {a} {b} {c}\n" for a, b, c in faces)


TRI = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]


def _ply_ascii(verts, faces) -> str:
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(verts)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    return head + "".join(f"{x} {y} {z}\n" for x, y, z in verts) + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)


def _scene(body: str) -> str:
    return body if body.endswith("\n") else body + "\n"


def _camera_args(tmp: Path, **changes):
    d = {**GOOD_CAMERA, **changes}
    d = {k: v for k, v in d.items() if v is not _DROP}
    _write(tmp, "cam.json", json.dumps(d))
    return ["figure1", "--camera", "cam.json"]


_DROP = object()


def _unreadable_mesh(tmp: Path):
    if IS_ROOT:
        pytest.skip(ROOT_REASON)
    name = _write(tmp, "locked.obj", _obj(TRI, [(1, 2, 3)]))
    os.chmod(tmp / name, 0)
    return [name]


def _no_permission_dir(tmp: Path):
    if IS_ROOT:
        pytest.skip(ROOT_REASON)
    (tmp / "ro").mkdir()
    os.chmod(tmp / "ro", 0o555)
    return ["figure1", "--out", "ro/x.png"]


def _huge_render(pixels: int, args):
    """Args of a render whose memory estimate (about `pixels` render pixels) exceeds this machine."""
    from warp_sshao.cli import options as cli

    avail = cli.available_memory()
    if avail is not None and pixels * cli.BYTES_PER_PIXEL < 0.8 * avail:
        pytest.skip(f"this machine has {avail / 2**30:.0f} GiB available: the render would fit")
    return args


def _dir_as_output(tmp: Path):
    (tmp / OUT_DIR / "img.exr").mkdir()
    return ["figure1", "--out", f"{OUT_DIR}/img.exr"]


# (id, maker(tmp) -> args, expected message fragments); every case expects exit code 2.
CASES = [
    # --- mesh files ---------------------------------------------------------------------------------
    ("mesh-missing", lambda t: ["nothere.ply"], ["nothere.ply", "neither a built-in scene", "existing file"]),
    ("mesh-unreadable-chmod000", _unreadable_mesh, ["locked.obj", "unreadable"]),
    ("mesh-is-a-directory", lambda t: ((t / "dir.ply").mkdir(), ["dir.ply"])[1], ["dir.ply", "is a directory"]),
    ("mesh-corrupt-ply", lambda t: [_write(t, "junk.ply", b"ply\nformat binary_little_endian 1.0\n\x00\xff\x13garbage" * 7)],
     ["mesh file 'junk.ply'", "corrupt"]),
    ("mesh-corrupt-glb", lambda t: [_write(t, "junk.glb", bytes(range(256)) * 4)], ["mesh file 'junk.glb'", "corrupt"]),
    ("mesh-empty-file", lambda t: [_write(t, "empty.stl", b"")], ["mesh file 'empty.stl'", "empty"]),
    ("mesh-nan-vertex", lambda t: [_write(t, "nan.obj", _obj([(0, 0, 0), ("nan", 0, 0), (0, 1, 0)], [(1, 2, 3)]))],
     ["mesh file 'nan.obj'", "vertex 1", "finite"]),
    ("mesh-inf-vertex", lambda t: [_write(t, "inf.ply", _ply_ascii([(0, 0, 0), (1, 0, 0), (0, "inf", 0)], [(0, 1, 2)]))],
     ["mesh file 'inf.ply'", "vertex 2", "finite"]),
    ("mesh-obj-face-out-of-range", lambda t: [_write(t, "oob.obj", _obj(TRI, [(1, 2, 9)]))],
     ["mesh file 'oob.obj'", "out of range"]),
    ("mesh-ply-face-out-of-range", lambda t: [_write(t, "oob.ply", _ply_ascii(TRI, [(0, 1, 7)]))],
     ["mesh file 'oob.ply'", "face index 7 out of range"]),
    ("mesh-all-degenerate", lambda t: [_write(t, "flat.obj", _obj([(0, 0, 0), (1, 1, 1), (2, 2, 2), (5, 5, 5)],
                                                                  [(1, 2, 3), (1, 1, 4), (2, 3, 4)]))],
     ["mesh file 'flat.obj'", "all 3 triangles are degenerate"]),
    ("mesh-no-faces", lambda t: [_write(t, "points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")],
     ["mesh file 'points.obj'", "no triangles"]),
    ("mesh-huge-coordinates", lambda t: [_write(t, "huge.obj", _obj([(0, 0, 0), (1e13, 0, 0), (0, 1e13, 0)], [(1, 2, 3)]))],
     ["mesh file 'huge.obj'", "vertex coordinates reach 1e+13", "supported"]),  # segfaulted in the kernels
    ("mesh-unsupported-ext", lambda t: [_write(t, "model.fbx", b"xx")], ["model.fbx", "unsupported file type"]),
    # --- scene files --------------------------------------------------------------------------------
    ("scene-unknown-key", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "box"\nalbdo = [1, 1, 1]'))],
     ["scene file 's.toml'", "unknown key 'mesh[0].albdo'"]),
    ("scene-unknown-top-key", lambda t: [_write(t, "s.toml", _scene('lights = 3\n[[mesh]]\nshape = "box"'))],
     ["scene file 's.toml'", "unknown key 'lights'"]),
    ("scene-wrong-type", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "box"\nsize = "big"'))],
     ["scene file 's.toml'", "'mesh[0].size'", "must be a number"]),
    ("scene-wrong-type-render", lambda t: [_write(t, "s.toml", _scene('[render]\nsamples = "many"\n[[mesh]]\nshape = "box"'))],
     ["s.toml", "samples", "whole number"]),
    ("scene-missing-mesh-file", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nfile = "gone.ply"'))],
     ["scene file 's.toml'", "'mesh[0].file'", "gone.ply", "does not exist"]),
    ("scene-bad-referenced-mesh",
     lambda t: (_write(t, "e.obj", b""), [_write(t, "s.toml", _scene('[[mesh]]\nfile = "e.obj"'))])[1],
     ["scene file 's.toml'", "mesh[0].file", "e.obj", "empty"]),
    ("scene-toml-syntax", lambda t: [_write(t, "s.toml", _scene('[[mesh]\nshape = "box"'))],
     ["scene file 's.toml'", "not valid TOML"]),
    ("scene-unknown-shape", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "cone"'))],
     ["scene file 's.toml'", "'mesh[0].shape'", "cone", "box, plane, sphere"]),
    ("scene-no-mesh", lambda t: [_write(t, "s.toml", _scene('name = "x"'))], ["scene file 's.toml'", "no [[mesh]]"]),
    ("scene-bad-camera", lambda t: [_write(t, "s.toml", _scene('[camera]\neye = [0, 0, 0]\ntarget = [0, 0, 0]\n'
                                                               'fov_y_deg = 45\n[[mesh]]\nshape = "box"'))],
     ["scene file 's.toml'", "'eye' equals 'target'"]),
    ("scene-bad-render-value", lambda t: [_write(t, "s.toml", _scene('[render]\nbands = 9\n[[mesh]]\nshape = "box"'))],
     ["s.toml", "bands", "[1, 4]"]),
    ("scene-transform-overflow", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "box"\ntranslate = [1e39, 0, 0]'))],
     ["scene file 's.toml'", "'mesh[0].translate'", "[-1e+08, 1e+08]", "1e+39"]),
    ("scene-scale-huge", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "box"\nscale = 1e30'))],
     ["scene file 's.toml'", "'mesh[0]'", "5e+29"]),  # used to segfault
    ("scene-scale-tiny", lambda t: [_write(t, "s.toml", _scene('[[mesh]]\nshape = "box"\nscale = 1e-30'))],
     ["scene file 's.toml'", "'mesh[0]'", "spans 1.73e-30", "at least 1e-09"]),  # not "transform ... is singular"
    # --- camera files -------------------------------------------------------------------------------
    ("camera-missing-file", lambda t: ["figure1", "--camera", "nocam.json"], ["camera file 'nocam.json'", "does not exist"]),
    ("camera-missing-key", lambda t: _camera_args(t, fov_y_deg=_DROP), ["cam.json", "missing camera key 'fov_y_deg'"]),
    ("camera-unknown-key", lambda t: _camera_args(t, fov=45), ["cam.json", "unknown camera key 'fov'"]),
    ("camera-zero-width", lambda t: _camera_args(t, width=0), ["cam.json", "'width'", "got 0"]),
    ("camera-negative-height", lambda t: _camera_args(t, height=-12), ["cam.json", "'height'", "got -12"]),
    ("camera-fractional-width", lambda t: _camera_args(t, width=16.5), ["cam.json", "'width'", "whole number"]),
    ("camera-fov-0", lambda t: _camera_args(t, fov_y_deg=0), ["cam.json", "fov_y_deg", "(0, 180)"]),
    ("camera-fov-180", lambda t: _camera_args(t, fov_y_deg=180), ["cam.json", "fov_y_deg", "(0, 180)"]),
    ("camera-eye-is-target", lambda t: _camera_args(t, eye=[1, 2, 3], target=[1, 2, 3]),
     ["cam.json", "'eye' equals 'target'"]),
    ("camera-up-parallel", lambda t: _camera_args(t, eye=[0, 5, 0], target=[0, 0, 0], up=[0, 1, 0]),
     ["cam.json", "'up'", "parallel to the view direction"]),
    ("camera-nan-eye", lambda t: (_write(t, "cam.json", json.dumps(GOOD_CAMERA).replace("[0, 1, 3]", "[0, NaN, 3]")),
                                  ["figure1", "--camera", "cam.json"])[1], ["cam.json", "'eye'", "finite"]),
    ("camera-huge-eye", lambda t: _camera_args(t, eye=[1e300, 0, 0], target=[0, 0, 0]),
     ["cam.json", "'eye'", "within"]),  # used to blame 'up' (and print numpy overflow warnings)
    ("camera-near-far", lambda t: _camera_args(t, near=2, far=1), ["cam.json", "near < far"]),
    ("camera-not-json", lambda t: (_write(t, "cam.json", "eye = [0, 1, 3]"), ["figure1", "--camera", "cam.json"])[1],
     ["camera file 'cam.json'", "not valid JSON"]),
    ("camera-not-object", lambda t: (_write(t, "cam.json", "[1, 2, 3]"), ["figure1", "--camera", "cam.json"])[1],
     ["camera file 'cam.json'", "JSON object"]),
    # --- settings -----------------------------------------------------------------------------------
    ("samples-0", lambda t: ["figure1", "--samples", "0"], ["'samples'", "[1, 4096]", "got 0"]),
    ("bands-0", lambda t: ["figure1", "--bands", "0"], ["'bands'", "[1, 4]", "got 0"]),
    ("bands-5", lambda t: ["figure1", "--bands", "5"], ["'bands'", "[1, 4]", "got 5"]),
    ("radius-0", lambda t: ["figure1", "--radius", "0"], ["'radius'", "> 0"]),
    ("radius-negative", lambda t: ["figure1", "--radius", "-1"], ["'radius'", "> 0", "-1"]),
    ("radius-nan", lambda t: ["figure1", "--radius", "nan"], ["'radius'", "> 0", "nan"]),
    ("radius-beyond-float32", lambda t: ["figure1", "--radius", "1e39"], ["'radius'", "at most", "'inf'"]),  # segfaulted
    ("radius-not-a-number", lambda t: ["figure1", "--radius", "big"], ["--radius", "expected a number or 'inf'", "big"]),
    ("lowpass-100", lambda t: ["figure1", "--lowpass", "100"], ["lowpass_sigma_deg", "[0, 90]", "100"]),
    ("gt-rays-0", lambda t: ["figure1", "--gt-rays", "0", "--method", "gt"], ["'gt_rays'", "[1, 65536]", "got 0"]),
    ("seed-negative", lambda t: ["figure1", "--seed", "-3"], ["'seed'", "got -3"]),
    ("samples-not-int", lambda t: ["figure1", "--samples", "lots"], ["--samples", "invalid int value", "lots"]),
    ("unknown-method", lambda t: ["figure1", "--method", "hbao"], ["--method", "invalid choice", "hbao"]),
    ("threads-0", lambda t: ["figure1", "--threads", "0"], ["--threads", ">= 1", "got 0"]),
    # --- resolution ---------------------------------------------------------------------------------
    ("width-0", lambda t: ["figure1", "--width", "0"], ["--width", "1..16384", "got 0"]),
    ("height-too-big", lambda t: ["figure1", "--height", "16385"], ["--height", "1..16384", "got 16385"]),
    ("memory-estimate", lambda t: _huge_render(16384 * 16384, ["figure1", "--width", "16384", "--height", "16384"]),
     ["image size 16384x16384", "needs about", "GiB", "available"]),
    ("memory-estimate-orbit", lambda t: _huge_render(4096 * 4096 * 3600 // 150, [  # every GIF frame stays in memory
        "figure1", "--width", "4096", "--height", "4096", "--orbit", "3600", "--out", f"{OUT_DIR}/x.gif"]),
     ["4096x4096 x 3600 frames", "needs about", "GiB"]),
    # --- output paths -------------------------------------------------------------------------------
    ("out-missing-dir", lambda t: ["figure1", "--out", "nodir/x.png"], ["nodir/x.png", "directory 'nodir' does not exist"]),
    ("out-is-dir", _dir_as_output, ["img.exr", "is a directory"]),
    ("out-jpg", lambda t: ["figure1", "--out", f"{OUT_DIR}/x.jpg"], ["x.jpg", "cannot write '.jpg'", ".exr, .png"]),
    ("out-no-extension", lambda t: ["figure1", "--out", f"{OUT_DIR}/x"], ["cannot write '(no extension)'"]),
    ("out-no-permission", _no_permission_dir, ["ro/x.png", "no permission"]),
    ("out-gif-without-orbit", lambda t: ["figure1", "--out", f"{OUT_DIR}/x.gif"], ["cannot write '.gif'"]),
    # --- scene names, devices, other options --------------------------------------------------------
    ("unknown-scene", lambda t: ["figure7"], ["scene 'figure7'", "figure1, corner, spheres"]),
    ("unknown-device", lambda t: ["figure1", "--device", "tpu"], ["--device", "unknown Warp device 'tpu'", "available: cpu"]),
    ("unknown-cuda-device", lambda t: ["figure1", "--device", "cuda:7"], ["--device", "'cuda:7'", "available:"]),
    ("orbit-1", lambda t: ["figure1", "--orbit", "1", "--out", f"{OUT_DIR}/x.gif"], ["--orbit", "2..3600", "got 1"]),
    ("fps-0", lambda t: ["figure1", "--orbit", "4", "--fps", "0", "--out", f"{OUT_DIR}/x.gif"], ["--fps", "got 0"]),
    ("compare-unknown", lambda t: ["figure1", "--compare", "ssao,bogus", "--out", f"{OUT_DIR}/x.png"],
     ["--compare", "bogus"]),
    ("unknown-option", lambda t: ["figure1", "--sampels", "4"], ["unrecognized arguments", "--sampels"]),
]


def _listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.mark.parametrize("make, fragments", [pytest.param(m, f, id=i) for i, m, f in CASES])
def test_bad_input(tmp_path, make, fragments):
    (tmp_path / OUT_DIR).mkdir()
    args = make(tmp_path)
    if "--out" not in args:
        args = [*args, "--out", f"{OUT_DIR}/render.exr"]
    if "--width" not in args:
        args = [*args, "--width", "16"]
    if "--height" not in args:
        args = [*args, "--height", "12"]
    before = _listing(tmp_path)
    r = run_cli([*args, "--quiet"], tmp_path)
    err_lines = r.stderr.splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(err_lines) == 1, r.stderr
    line = err_lines[0]
    assert line.startswith("warp-sshao") and "error: " in line, line
    assert "Traceback" not in r.stderr, r.stderr
    for frag in fragments:
        assert frag in line, (frag, line)
    assert r.stdout == "", r.stdout
    # nothing written: the folder holds exactly what the test put there (no output, no temp file)
    assert _listing(tmp_path) == before, _listing(tmp_path) ^ before
    assert not any((tmp_path / OUT_DIR).rglob("*.tmp"))


def test_case_table_is_large_and_distinct():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 25


def test_debug_shows_traceback(tmp_path):
    r = run_cli(["--debug", "render", "figure1", "--bands", "0", "--out", "x.png", *TINY], tmp_path)
    assert r.returncode != 0 and "Traceback" in r.stderr and "InputError" in r.stderr
    assert not (tmp_path / "x.png").exists()


# --- renders that are not errors ---------------------------------------------------------------------
def _box_obj(tmp: Path) -> str:
    import trimesh

    m = trimesh.creation.box((1.0, 1.0, 1.0))
    return _write(tmp, "box.obj", _obj(m.vertices.tolist(), (m.faces + 1).tolist()))


def _read(path):
    from warp_sshao.io import read_exr

    return read_exr(path)


EMPTY_NOTE = "no geometry is visible"
# a progress bar's line as tqdm writes it to a pipe: "<stage>:  25%|##   | 1/4 [...]"
_BAR = re.compile(r"^\S+: +\d+%\|")


def _messages(stderr: str) -> list[str]:
    """stderr without the progress bars a render shows when it runs over a second and the note that
    kernels are compiling (both on a cold kernel cache), and without blank lines."""
    from warp_sshao.cli.options import COMPILE_NOTE

    lines = (seg.rsplit("\r", 1)[-1].strip() for seg in stderr.split("\n"))
    return [line for line in lines if line and not _BAR.match(line) and line != COMPILE_NOTE]


@pytest.mark.parametrize("case", ["behind-camera", "empty-view", "inside-geometry"])
def test_degenerate_views_render(tmp_path, case):
    extra = []
    if case == "behind-camera":  # without the ground a bare mesh stands on, which this camera would see
        scene = _box_obj(tmp_path)
        cam = {**GOOD_CAMERA, "eye": [0, 0, 5], "target": [0, 0, 10]}
        extra = ["--no-ground"]
    elif case == "empty-view":  # figure1's ground is below; looking straight up sees only sky
        scene = "figure1"
        cam = {**GOOD_CAMERA, "eye": [0, 1, 0], "target": [0, 5, 0], "up": [0, 0, -1], "fov_y_deg": 40}
    else:  # inside the unit box, looking at its far wall
        scene = _box_obj(tmp_path)
        cam = {**GOOD_CAMERA, "eye": [0.1, 0.05, 0.2], "target": [0, 0, -1]}
    _write(tmp_path, "cam.json", json.dumps(cam))
    r = run_cli(["render", scene, "--camera", "cam.json", "--out", "x.exr", *extra], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "CUDA" not in r.stderr, r.stderr
    chans, _ = _read(tmp_path / "x.exr")
    for name, a in chans.items():
        assert np.isfinite(a).all(), name
    ao = chans["ao"]
    assert ((ao >= 0) & (ao <= 1)).all()
    if case == "inside-geometry":
        assert chans["A"].min() == 1.0  # walls everywhere, no empty pixel
        assert EMPTY_NOTE not in r.stderr
        assert _messages(r.stderr) == [], r.stderr
    else:
        assert chans["A"].max() == 0.0 and (chans["Z"] == 0).all() and (chans["prim_index"] == -1).all()
        for c in ("R", "G", "B", "ao"):
            assert (chans[c] == 0).all(), c
        assert _messages(r.stderr) == [f"warp-sshao: note: {EMPTY_NOTE} from this camera; the image is empty"]
        assert "wrote x.exr" in r.stdout


def test_empty_view_quiet_is_silent(tmp_path):
    cam = {**GOOD_CAMERA, "eye": [0, 1, 0], "target": [0, 5, 0], "up": [0, 0, -1]}
    _write(tmp_path, "cam.json", json.dumps(cam))
    r = run_cli(["render", "figure1", "--camera", "cam.json", "--out", "x.png", "--quiet"], tmp_path)
    assert r.returncode == 0 and r.stderr == "" and r.stdout == "", r.stderr
    assert (tmp_path / "x.png").is_file()


# --- determinism --------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["sshao", "ssao"])
def test_same_inputs_give_bit_identical_exr(tmp_path, method):
    args = ["render", "figure1", "--method", method, "--width", "24", "--height", "18", "--samples", "8",
            "--seed", "7", "--quiet"]
    for name in ("a.exr", "b.exr"):
        r = run_cli([*args, "--out", name], tmp_path)
        assert r.returncode == 0, r.stderr
    a, b = (tmp_path / "a.exr").read_bytes(), (tmp_path / "b.exr").read_bytes()
    ca, ha = _read(tmp_path / "a.exr")
    cb, hb = _read(tmp_path / "b.exr")
    assert ca.keys() == cb.keys() and "ao" in ca and "R" in ca and ("shT.0" in ca) == (method == "sshao")
    for k in ca:
        assert np.array_equal(ca[k].view(np.uint32), cb[k].view(np.uint32)), k
    assert {k: str(v) for k, v in ha.items()} == {k: str(v) for k, v in hb.items()}
    assert ha["method"] == method and ha["seed"] == "7"
    assert a == b
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "b.exr"]  # no temp files left
    # an output file gets ordinary permissions (umask), not mkstemp's private 0600
    mode = (tmp_path / "a.exr").stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask, oct(mode)
