"""Placeholder command module (filled in by its issue)."""


def add_arguments(p, cli) -> None:
    cli._add_scene_args(p)


def run(args) -> int:
    from .errors import InputError
    raise InputError("this command is not available yet")
