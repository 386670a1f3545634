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
