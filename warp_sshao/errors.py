"""Error types that the CLI maps to exit codes (2: bad input, 1: internal failure)."""


class InputError(Exception):
    """Bad user input: a mesh, scene, camera, setting or output path. Message is one line that
    names the input and what was expected."""
