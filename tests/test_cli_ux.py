"""The command line's own surface: --version, the top-level help."""
import tomllib
from pathlib import Path

import pytest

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
