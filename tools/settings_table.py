"""Regenerate the settings table (docs/settings.md) from the Settings dataclass's field docstrings.

    python tools/settings_table.py docs/settings.md
"""
from __future__ import annotations

import ast
import sys
from dataclasses import MISSING, fields
from pathlib import Path

from warp_sshao.settings import Settings

BEGIN, END = "<!-- settings:begin -->", "<!-- settings:end -->"
FLAGS = {"method": "--method", "samples": "--samples", "bands": "--bands", "radius": "--radius", "seed": "--seed",
         "distances": "--distances", "range_check": "--no-range-check", "interleave": "--no-interleave",
         "deinterleave": "--no-deinterleave", "lowpass_sigma_deg": "--lowpass", "gt_rays": "--gt-rays",
         "visibility": "--visibility", "slices": "--slices", "steps": "--steps", "thickness": "--thickness",
         "falloff": "--falloff"}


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
    docs = field_docs()
    rows = ["| setting | CLI | default | meaning, range and cost |", "|---|---|---|---|"]
    for f in fields(Settings):
        default = f.default if f.default is not MISSING else ""
        rows.append(f"| `{f.name}` | `{FLAGS.get(f.name, '')}` | `{default}` | {docs.get(f.name, '')} |")
    return "\n".join(rows)


def main(path: str) -> None:
    from warp_sshao.study.validate import update_readme

    update_readme(Path(path), table(), BEGIN, END)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/settings.md")
