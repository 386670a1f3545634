"""Error types that the CLI maps to exit codes (2: bad input, 1: internal failure), and the capture of
native libraries' stderr that keeps an error to one line."""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from typing import Iterator


class InputError(Exception):
    """Bad user input: a mesh, scene, camera, setting or output path. Message is one line that
    names the input and what was expected."""


class Captured:
    """What a native library wrote to file descriptor 2 inside ``capture_native_stderr``."""

    text: str = ""

    @property
    def first_line(self) -> str:
        lines = [l.strip() for l in self.text.splitlines() if l.strip()]
        return lines[0] if lines else ""


@contextlib.contextmanager
def capture_native_stderr() -> Iterator[Captured]:
    """Redirect file descriptor 2 to a temporary file for the block: C++ libraries (USD's
    "Warning: in _ReportErrors", Warp's CUDA driver line) write there directly, which would break
    the one-line error contract. The text is available afterwards as ``.text``."""
    out = Captured()
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # pragma: no cover - no usable fd 2
        yield out
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.text = tmp.read(1 << 16).decode(errors="replace")
