"""The package's imports run one way, with the data: foundations -> scene -> render -> study/viz -> cli."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "warp_sshao"
# Each layer may import its own modules and those of lower layers only. The foundations are the
# top-level modules (errors, settings, sh, sampling, io) and runtime/.
LAYERS = {"foundation": 0, "runtime": 0, "scene": 1, "render": 2, "study": 3, "viz": 3, "cli": 4, "__main__": 5}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "foundation"
    return parts[1] if parts[1] in LAYERS else "foundation"


def imports() -> list[tuple[str, str]]:
    """(importer, imported) for every relative import in the package, inside functions too."""
    edges = []
    for f in PACKAGE.rglob("*.py"):
        mod = module_name(f)
        pkg = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [a.name for a in node.names] if not node.module else [""]
                edges += [(mod, f"{target}.{n}".rstrip(".")) for n in names]
    return edges


def test_layout_is_interesting():
    edges = imports()
    assert len(edges) > 100
    assert {layer(a) for a, _ in edges} >= {"scene", "render", "study", "viz", "cli"}


def test_imports_run_with_the_data():
    backward = [(a, b) for a, b in imports() if LAYERS[layer(b)] > LAYERS[layer(a)]]
    assert not backward, backward


def test_study_and_viz_do_not_import_each_other():
    cross = [(a, b) for a, b in imports() if {layer(a), layer(b)} == {"study", "viz"}]
    assert not cross, cross


def test_no_module_imports_the_dispatcher():
    users = [a for a, b in imports() if b == "warp_sshao.cli.main" and a != "warp_sshao.__main__"]
    assert not users, users
