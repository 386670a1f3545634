"""Regenerate the settings table (docs/settings.md) from the Settings dataclass's field docstrings.

    python tools/settings_table.py docs/settings.md
"""
from __future__ import annotations

import ast
import sys
from dataclasses import MISSING, fields
from pathlib import Path

from warp_sshao.settings import PER_ESTIMATOR, Settings, default_text

BEGIN, END = "<!-- settings:begin -->", "<!-- settings:end -->"


def flags() -> dict[str, str]:
    """Each setting's option of ``warp-sshao render`` (its dest is the field's name): the parser is the one source."""
    import argparse

    from warp_sshao.cli.main import _build_parser

    sub = next(a for a in _build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.option_strings[-1] for a in sub.choices["render"]._actions if a.option_strings}


def field_docs() -> dict[str, str]:
    src = Path(sys.modules[Settings.__module__].__file__).read_text()
    cls = next(n for n in ast.parse(src).body if isinstance(n, ast.ClassDef) and n.name == "Settings")
    docs, last = {}, None
    for node in cls.body:
        if isinstance(node, ast.AnnAssign):
            last = node.target.id
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and last:
            docs[last] = " ".join(node.value.value.split())
            last = None
    return docs


def table() -> str:
    docs, flag = field_docs(), flags()
    rows = ["| setting | CLI | default | meaning, range and cost |", "|---|---|---|---|"]
    for f in fields(Settings):
        default = default_text(f.name) if f.name in PER_ESTIMATOR else f.default if f.default is not MISSING else ""
        rows.append(f"| `{f.name}` | `{flag.get(f.name, '')}` | `{default}` | {docs.get(f.name, '')} |")
    return "\n".join(rows)


def main(path: str) -> None:
    from warp_sshao.study.validate import update_readme

    update_readme(Path(path), table(), BEGIN, END)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/settings.md")
