"""Hostile and absurd inputs through the real CLI, one class of failure per block: exit code 2, one
line on stderr naming the input and what was expected, no traceback, nothing written or created (no
output, no temporary file, no out/ folder), and an existing output left untouched."""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_cli_errors import GOOD_CAMERA, TRI, _listing, _obj, _ply_ascii, _write

OLD = b"the previous output"
AS_4G = "--address-space=4"  # test-only argument: run under RLIMIT_AS of this many GiB


def _run(args, cwd, env=None, preexec=None, timeout=120):
    e = dict(os.environ, PYTHONUNBUFFERED="1")
    e.pop("WARP_SSHAO_THREADS", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "warp_sshao", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=e, preexec_fn=preexec)


def _toml(tmp: Path, body: str, name: str = "s.toml") -> list[str]:
    return [_write(tmp, name, body if body.endswith("\n") else body + "\n")]


BOX = '[[mesh]]\nshape = "box"\n'
LIGHT = '[[light]]\ndirection = [0, 1, 0]\n'


def _camera(tmp: Path, text: str) -> list[str]:
    return ["corner", "--camera", _write(tmp, "cam.json", text)]


def _env_exr(tmp: Path, value: float) -> str:
    from warp_sshao.io import write_exr

    write_exr(tmp / "sky.exr", {c: np.full((4, 8), value, np.float32) for c in "RGB"})
    return "sky.exr"


def _fifo(tmp: Path, name: str) -> str:
    os.mkfifo(tmp / name)
    return name


def _symlink(tmp: Path, name: str, target: str) -> str:
    os.symlink(target, tmp / name)
    return name


def _big_declared_ply(tmp: Path) -> list[str]:
    """A PLY whose header declares 200M faces: refused from the header, before any parsing."""
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nelement face 200000000\nproperty list uchar int vertex_indices\nend_header\n")
    return [_write(tmp, "huge.ply", head.encode() + bytes(64))]


# (id, maker(tmp) -> CLI args (a render unless the args name a command), expected fragments)
CASES = [
    # 1. memory: estimated from the declared sizes before any mesh is built (under `ulimit -v 4 GiB`,
    # so that the outcome does not depend on this machine's memory)
    ("mem-sphere-4096", lambda t: _toml(t, '[[mesh]]\nshape = "sphere"\nsegments = 4096') + [AS_4G],
     ["s.toml", "67092480 triangles (as declared)", "GiB", "available"]),
    ("mem-planes", lambda t: _toml(t, ('[[mesh]]\nshape = "plane"\nsubdivisions = 2048\n' * 6)) + [AS_4G],
     ["s.toml", "50331648 triangles", "GiB"]),
    ("mem-sparse-obj", lambda t: (_write(t, "big.obj", b""), os.truncate(t / "big.obj", 100 << 30),  # sparse
                                  ["big.obj", AS_4G])[2],
     ["big.obj", "3579139413 triangles (as declared)", "GiB"]),
    ("ply-header-lies", _big_declared_ply, ["huge.ply", "truncated", "200000000 faces"]),  # not a memory error
    ("toml-ply-header-lies", lambda t: (_big_declared_ply(t), _toml(t, '[[mesh]]\nfile = "huge.ply"'))[1],
     ["s.toml", "mesh[0].file", "huge.ply", "truncated"]),
    # 3. absurd physical quantities: the range is in the message
    ("light-color-1e300", lambda t: _toml(t, BOX + LIGHT + "color = [1e300, 1e300, 1e300]"),
     ["'light[0].color'", "[0, 1e+06]"]),
    ("light-color-negative", lambda t: _toml(t, BOX + LIGHT + "color = [1, -1, 1]"), ["'light[0].color'", "[0, 1e+06]"]),
    ("light-radius-1e-200", lambda t: _toml(t, BOX + LIGHT + "angular_radius_deg = 1e-200"),
     ["'light[0].angular_radius_deg'", "[0.01, 90]"]),
    ("light-radius-91", lambda t: _toml(t, BOX + LIGHT + "angular_radius_deg = 91"), ["angular_radius_deg", "[0.01, 90]"]),
    ("sky-1e7", lambda t: _toml(t, BOX + "[sky]\ncolor = [1e7, 0, 0]"), ["'sky.color'", "[0, 1e+06]"]),
    ("env-scale-1e308", lambda t: (_env_exr(t, 1.0), _toml(t, BOX + '[environment]\nfile = "sky.exr"\nscale = 1e308'))[1],
     ["'environment.scale'", "[0, 1e+06]"]),
    ("env-too-bright", lambda t: (_env_exr(t, 5e5), _toml(t, BOX + '[environment]\nfile = "sky.exr"\nscale = 10'))[1],
     ["sky.exr", "5e+06", "at most 1e+06"]),
    ("velocity-1e38", lambda t: _toml(t, BOX + "[mesh.animation]\nvelocity = [1e38, 0, 0]"),
     ["'mesh[0].animation.velocity'", "[-1e+08, 1e+08]"]),
    ("spin-1e300", lambda t: _toml(t, BOX + "[mesh.animation]\ndegrees_per_second = 1e300"),
     ["'mesh[0].animation.degrees_per_second'", "[-1e+06, 1e+06]"]),
    ("rotate-1e300", lambda t: _toml(t, BOX + "rotate_deg = [1e300, 0, 0]"), ["'mesh[0].rotate_deg'", "[-1e+06, 1e+06]"]),
    ("box-size-1e39", lambda t: _toml(t, '[[mesh]]\nshape = "box"\nsize = 1e39'),  # printed overflow warnings
     ["'mesh[0]' (its shape parameters)", "beyond the supported"]),
    ("orbit-flies-away", lambda t: _toml(t, BOX + "[mesh.animation]\nvelocity = [1e7, 0, 0]") +
     ["--orbit", "48", "--fps", "0.01", "--out", "o.gif"], ["animation moves vertices", "--orbit 48 at --fps 0.01", "1e+08"]),
    # 4. outputs that cannot be written, found before the render
    ("out-proc", lambda t: ["corner", "--out", "/proc/x.exr"], ["/proc/x.exr", "cannot write in '/proc'"]),
    ("out-sys", lambda t: ["corner", "--out", "/sys/x.png"], ["/sys/x.png", "cannot write in '/sys'"]),
    ("out-name-300", lambda t: ["corner", "--out", "a" * 300 + ".png"], ["file name is 304 bytes", "at most 255"]),
    ("out-dangling-folder", lambda t: ["corner", "--out", _symlink(t, "gone", "/nonexistent/dir") + "/x.png"],
     ["gone/x.png", "symbolic link to a missing directory"]),
    ("out-default-dangling", lambda t: (_symlink(t, "out", "/nonexistent/dir"), ["corner"])[1],
     ["out/corner_sshao.png", "symbolic link to a missing directory"]),
    ("out-fifo", lambda t: ["corner", "--out", _fifo(t, "pipe.png")], ["pipe.png", "not a regular file"]),
    ("bench-json-proc", lambda t: ["bench", "corner", "--json", "/proc/b.json"], ["/proc/b.json", "cannot write"]),
    ("validate-out-proc", lambda t: ["validate", "corner", "--out", "/proc/v"], ["/proc/v", "cannot write in '/proc'"]),
    ("validate-out-under-file", lambda t: ["validate", "corner", "--out", _write(t, "f.txt", "x") + "/v"],
     ["'f.txt' exists and is not a directory"]),
    ("inspect-shot-proc", lambda t: ["inspect", "corner", "--screenshot", "/proc/i.png"], ["/proc/i.png", "cannot write"]),
    # 5. hostile JSON and TOML
    ("camera-deep-json", lambda t: _camera(t, "[" * 100000), ["cam.json", "nested too deeply"]),
    ("camera-deep-objects", lambda t: _camera(t, '{"a": ' * 50000 + "1" + "}" * 50000), ["cam.json", "nested too deeply"]),
    ("camera-5001-digits", lambda t: _camera(t, json.dumps(GOOD_CAMERA).replace('"width": 16', '"width": ' + "9" * 5001)),
     ["cam.json", "not valid JSON", "digits"]),
    ("toml-deep-arrays", lambda t: _toml(t, "a = " + "[" * 50000 + "]" * 50000), ["s.toml", "nested too deeply"]),
    ("toml-5001-digits", lambda t: _toml(t, "[render]\nsamples = " + "9" * 5001 + "\n" + BOX), ["s.toml", "not valid TOML"]),
    ("width-5001-digits", lambda t: ["corner", "--width", "9" * 5001], ["--width", "invalid int value", "characters"]),
    # 6. inputs that rendered wrong images with exit 0
    ("obj-index-0", lambda t: [_write(t, "z.obj", _obj(TRI + [(1, 1, 0)], [(0, 2, 3)]))],
     ["z.obj", "line 5", "face index 0", "count from 1"]),
    ("obj-index-0-slashes", lambda t: [_write(t, "z.obj", _obj(TRI, []) + "vt 0 0\nf 1/1 0/1 3/1\n")],
     ["z.obj", "face index 0"]),
    ("toml-box-at-9e7", lambda t: _toml(t, BOX + "translate = [9e7, 0, 0]"),
     ["'mesh[0]' (translate, rotate_deg, scale)", "float32 resolves steps of 8"]),
    ("obj-tiny-far", lambda t: [_write(t, "far.obj", _obj([(1e7, 0, 0), (1e7, 0.01, 0), (1e7, 0, 0.01)], [(1, 2, 3)]))],
     ["far.obj", "spans 0.0141", "float32 resolves steps of 1"]),
    ("fov-1e-8", lambda t: _camera(t, json.dumps({**GOOD_CAMERA, "fov_y_deg": 1e-8})), ["cam.json", "fov_y_deg", "float32"]),
    # 7. frame rates a GIF cannot hold
    ("fps-0.001", lambda t: ["corner", "--orbit", "2", "--fps", "0.001", "--out", "o.gif"], ["--fps", "[0.01, 100]"]),
    ("fps-1000", lambda t: ["corner", "--orbit", "2", "--fps", "1000", "--out", "o.gif"], ["--fps", "[0.01, 100]"]),
    ("fps-nan", lambda t: ["corner", "--orbit", "2", "--fps", "nan", "--out", "o.gif"], ["--fps", "got nan"]),
    # 8. refused before out/ is created (no --out: the default out/SCENE_METHOD.png)
    ("no-out-dir-device", lambda t: ["corner", "--device", "tpu"], ["unknown Warp device 'tpu'"]),
    ("no-out-dir-threads", lambda t: ["corner", "--threads", "0"], ["--threads", "got 0"]),
    ("no-out-dir-threads-huge", lambda t: ["corner", "--threads", "100000"], ["--threads", "at most 1024"]),
    ("no-out-dir-scene", lambda t: ["nothere.ply"], ["nothere.ply"]),
    # 9. one line: native warnings captured, control characters escaped
    ("usd-missing-layer", lambda t: [_write(t, "m.usda", '#usda 1.0\n(\n    subLayers = [@gone.usda@]\n)\n'
                                            'def Mesh "m" {\n    point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n'
                                            '    int[] faceVertexCounts = [3]\n    int[] faceVertexIndices = [0, 1, 2]\n}\n')],
     ["m.usda", "could not compose", "gone.usda"]),
    ("out-newline", lambda t: ["corner", "--out", "no\ndir/x.png"], ["no\\ndir/x.png", "does not exist"]),
    ("scene-newline", lambda t: ["bad\nname"], ["scene 'bad\\nname'"]),
    # 10. the environment
    ("threads-env-abc", lambda t: ["corner", "--env", "WARP_SSHAO_THREADS=abc"], ["WARP_SSHAO_THREADS", "'abc'", "1..1024"]),
    ("threads-env-0", lambda t: ["corner", "--env", "WARP_SSHAO_THREADS=0"], ["WARP_SSHAO_THREADS", "'0'"]),
    ("threads-env-with-flag", lambda t: ["corner", "--threads", "2", "--env", "WARP_SSHAO_THREADS=-4"],
     ["WARP_SSHAO_THREADS", "'-4'"]),
    # 11. messages that say what is wrong
    ("toml-mesh-is-dir", lambda t: ((t / "d.ply").mkdir(), _toml(t, '[[mesh]]\nfile = "d.ply"'))[1],
     ["'mesh[0].file'", "d.ply", "is a directory"]),
    ("toml-mesh-dev-zero", lambda t: (_symlink(t, "z.ply", "/dev/zero"), _toml(t, '[[mesh]]\nfile = "z.ply"'))[1],
     ["'mesh[0].file'", "z.ply", "not a regular file"]),
    ("mesh-dev-zero", lambda t: [_symlink(t, "z.stl", "/dev/zero")], ["z.stl", "not a regular file"]),
    ("camera-is-dir", lambda t: ((t / "c.json").mkdir(), ["corner", "--camera", "c.json"])[1],
     ["camera file 'c.json'", "is a directory"]),
    ("camera-fifo", lambda t: ["corner", "--camera", _fifo(t, "c.json")], ["camera file 'c.json'", "not a regular file"]),
    ("ply-truncated-ascii", lambda t: [_write(t, "t.ply", _ply_ascii(TRI + [(1, 1, 0)], [(0, 1, 2), (1, 3, 2)])
                                              .rsplit("3 1 3 2\n", 1)[0])],
     ["t.ply", "truncated", "declares 4 vertices and 2 faces", "1 triangles"]),
    ("ply-truncated-binary", lambda t: [_write(t, "t.ply", _binary_ply(3, 1)[:-5])],
     ["t.ply", "truncated", "at least", "bytes"]),
    ("off-truncated", lambda t: [_write(t, "t.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1 2\n")],
     ["t.off", "truncated", "declares 4 vertices and 2 faces"]),
    # 12. a radius float32 cannot resolve at the scene's coordinates
    ("radius-1e-6", lambda t: ["corner", "--radius", "1e-6"], ["'radius'", "1e-06", "float32", "at least"]),
    ("radius-denormal", lambda t: ["corner", "--radius", "1e-320"], ["'radius'", "float32"]),
]


def _binary_ply(nv: int, nf: int) -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    v = np.array(TRI[:nv], "<f4").tobytes()
    f = b"".join(bytes([3]) + np.array([0, 1, 2], "<i4").tobytes() for _ in range(nf))
    return head + v + f


@pytest.mark.parametrize("make, fragments", [pytest.param(m, f, id=i) for i, m, f in CASES])
def test_hostile_input(tmp_path, make, fragments):
    args = list(make(tmp_path))
    env, preexec = {}, None
    if AS_4G in args:
        args.remove(AS_4G)

        def preexec():
            resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
    while "--env" in args:
        k = args.index("--env")
        key, value = args[k + 1].split("=", 1)
        env[key] = value
        del args[k:k + 2]
    if args[0] not in ("bench", "validate", "inspect"):
        args = ["render", *args]
    existing = None
    out = args[args.index("--out") + 1] if "--out" in args else None
    if out and "\n" not in out and not out.startswith("/") and len(out) < 255 and (tmp_path / out).parent.is_dir() \
            and not (tmp_path / out).exists():
        existing = tmp_path / out  # an existing output must stay untouched
        existing.write_bytes(OLD)
    if args[0] == "render" and "--width" not in args:
        args += ["--width", "16", "--height", "12"]
    before = _listing(tmp_path)
    r = _run([*args, "--quiet"] if args[0] in ("render", "validate") else args, tmp_path, env, preexec)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("warp-sshao") and "error: " in lines[0] and "Traceback" not in r.stderr, r.stderr
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    assert r.stdout == "", r.stdout
    assert _listing(tmp_path) == before, _listing(tmp_path) ^ before  # no output, temp file or out/
    if existing is not None:
        assert existing.read_bytes() == OLD


def test_hostile_case_table_is_distinct():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 50


# --- the memory estimate bounds the real peak -----------------------------------------------------
def _peak_rss_of(args, cwd) -> int:
    """Peak resident bytes of one CLI run (ru_maxrss of the waited-for child)."""
    code = ("import resource, subprocess, sys; "
            "r = subprocess.run([sys.executable, '-m', 'warp_sshao', *sys.argv[1:]]); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 if r.returncode == 0 else -1)")
    r = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    return int(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("spec", ['[[mesh]]\nshape = "sphere"\nsegments = 256\n',
                                  '[[mesh]]\nshape = "torus"\nsegments = 300\nrotate_deg = [20, 0, 0]\n', "ply"])
def test_memory_estimate_bounds_the_peak(tmp_path, spec):
    """Measured peak RSS <= the estimate made from the declared sizes < 2x the peak (0.26M triangles
    per case: large enough that geometry, not the interpreter, is what is estimated)."""
    from warp_sshao.cli.options import estimate_peak_bytes
    from warp_sshao.scene.files import declared_meshes

    if spec == "ply":  # a binary 360 x 360 cell grid
        n = 360
        t = np.linspace(-1, 1, n + 1)
        zz, xx = np.meshgrid(t, t, indexing="ij")
        v = np.stack([xx.ravel(), 0.1 * np.sin(3 * xx.ravel()), zz.ravel()], 1).astype("<f4")
        a = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
        f = np.concatenate([np.stack([a, a + n + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + 1], 1)])
        rec = np.empty(len(f), dtype=[("k", "u1"), ("i", "<i4", 3)])
        rec["k"], rec["i"] = 3, f
        name = "grid.ply"
        head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
                f"property float z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
        (tmp_path / name).write_bytes(head.encode() + v.tobytes() + rec.tobytes())
    else:
        name = _toml(tmp_path, spec)[0]
    declared = declared_meshes(tmp_path / name)
    estimate = estimate_peak_bytes(declared, 64 * 48)
    peak = _peak_rss_of(["render", name, "--width", "64", "--height", "48", "--out", "x.png", "--quiet"], tmp_path)
    assert peak > 0
    assert peak <= estimate < 2 * peak, (peak / 2**20, estimate / 2**20)


def test_memory_guard_under_ulimit(tmp_path):
    """Under `ulimit -v` the address space left is what counts: 16.8M triangles are refused up front
    (they used to end in MemoryError, exit 1, after the sphere was half built)."""
    limit = 3 << 30

    def cap():
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    name = _toml(tmp_path, '[[mesh]]\nshape = "sphere"\nsegments = 2048')[0]
    r = _run(["render", name, "--width", "16", "--height", "12", "--out", "x.png"], tmp_path, preexec=cap)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.splitlines()) == 1 and "16769024 triangles" in r.stderr and "available" in r.stderr, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["s.toml"]


# --- the user's disk -----------------------------------------------------------------------------
def test_file_size_limit_is_the_users_disk(tmp_path):
    """A write the disk refuses (here `ulimit -f`: EFBIG, as ENOSPC for a full disk) is exit 2 with one
    line, and the existing output stays as it was."""
    def cap():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    (tmp_path / "x.exr").write_bytes(OLD)
    r = _run(["render", "corner", "--width", "48", "--height", "36", "--samples", "4", "--out", "x.exr", "--quiet"],
             tmp_path, preexec=cap)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and "output 'x.exr'" in lines[0] and "File too large" in lines[0], r.stderr
    assert "existing file is unchanged" in lines[0]
    assert (tmp_path / "x.exr").read_bytes() == OLD
    assert sorted(os.listdir(tmp_path)) == ["x.exr"]


# --- signals --------------------------------------------------------------------------------------
def test_signal_handler_removes_temp_files(tmp_path):
    """The one handler for SIGINT/SIGTERM/SIGHUP removes every temporary output first, then unwinds."""
    from warp_sshao.cli.main import Interrupted, _on_signal
    from warp_sshao.io import atomic_output

    with pytest.raises(Interrupted) as info:
        with atomic_output(tmp_path / "r.exr") as tmp:
            Path(tmp).write_bytes(b"partial")
            assert os.listdir(tmp_path) == [Path(tmp).name]
            _on_signal(signal.SIGTERM, None)
    assert info.value.signum == signal.SIGTERM
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("sig, out", [(signal.SIGTERM, None), (signal.SIGHUP, "X.exr")])
def test_sigterm_sighup_leave_nothing(tmp_path, sig, out):
    """SIGTERM without --out (out/ was created for the render: removed again) and SIGHUP with one:
    exit 128 + signal, one line, no file and no folder left."""
    import time

    from test_interrupt import _Reader

    args = ["render", "figure1", "--method", "sshao", "--visibility", "points", "--samples", "4096", "--width", "1600",
            "--height", "1200",
            "--quiet"] + (["--out", out] if out else [])
    p = subprocess.Popen([sys.executable, "-m", "warp_sshao", *args], cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    err = _Reader(p.stderr)
    err.start()
    try:
        t0 = time.monotonic()
        while not (tmp_path / "out").exists() and out is None and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        time.sleep(3.0)
        assert p.poll() is None, err.text
        p.send_signal(sig)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err.join(5)
    assert p.returncode == 128 + sig, err.text
    lines = [l for l in err.text.splitlines() if l.strip()]
    assert lines == [f"warp-sshao: stopped by {signal.Signals(sig).name}; no output written"], err.text
    assert os.listdir(tmp_path) == []
