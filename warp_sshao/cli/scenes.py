"""``warp-sshao scenes``: list the built-in scenes."""
from __future__ import annotations


def add_arguments(p) -> None:
    pass


def run(_args) -> int:
    from ..scene.files import list_scenes

    for name, desc in list_scenes():
        print(f"{name:10s} {desc}")
    return 0
