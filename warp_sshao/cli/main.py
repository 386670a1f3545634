"""Command line: ``warp-sshao render|validate|inspect|bench|scenes``. Thin: parsing, validation at the
boundary, progress and summaries; the work is in the library. Heavy imports stay inside commands.

Exit codes: 0 success, 2 bad input (one line on stderr), 1 internal failure, 3 a claim of
``validate --strict`` does not hold, 130 interrupted.
"""
from __future__ import annotations

import argparse
import os
import sys

from .. import __version__
from ..errors import InputError
from . import bench, inspect, render, scenes, validate

# subcommand -> module with add_arguments(parser) and run(args) -> int; those modules import only
# the standard library at top level so that building the parser stays fast.
COMMANDS = {
    "render": (render, "render a scene to EXR/PNG/GIF"),
    "validate": (validate, "measure every method against the ray-traced truth"),
    "inspect": (inspect, "3D view of the G-buffer and per-pixel occlusion lobes (pyvista)"),
    "bench": (bench, "time every stage (median after warm-up)"),
    "scenes": (scenes, "list the built-in scenes"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error contract: exit 2 and ONE line on stderr (no usage block)."""

    def error(self, message: str):
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


DESCRIPTION = ("Screen Space Spherical Harmonics Occlusion (SSSHO) rendered with NVIDIA Warp, measured against "
               "a ray-traced truth.")
EPILOG = ("'warp-sshao' alone, or with only a scene, renders it (the 'render' command). "
          "'warp-sshao COMMAND --help' lists a command's options. "
          "Exit codes: 0 success, 2 bad input, 1 internal failure, 3 a claim of 'validate --strict' fails, "
          "130 interrupted.")


def _build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="warp-sshao", description=DESCRIPTION, epilog=EPILOG)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name, (mod, helptext) in COMMANDS.items():
        p = sub.add_parser(name, help=helptext, description=helptext)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        mod.add_arguments(p)
    return ap


def main(argv: list[str] | None = None) -> int:
    as_program = argv is None
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:  # also during the imports and parsing before a command runs
        print("warp-sshao: interrupted; no output written", file=sys.stderr)
        if as_program:
            _exit_now_if_busy(130)
        return 130


def _exit_now_if_busy(code: int) -> None:
    """After an interrupt, worker threads may still be inside a long Warp launch (a tile of a
    screen-space method); the interpreter would wait for them at exit (tens of seconds). Outputs are
    already cleaned up (atomic_output ran its except clause on the way out), so exit right away."""
    import threading

    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # pragma: no cover
                pass
        os._exit(code)


def _main(argv: list[str]) -> int:
    from ..runtime.parallel import quiet_warp

    quiet_warp()  # the CLI owns the terminal
    parser = _build_parser()
    rest = [a for a in argv if a != "--debug"]
    if not rest or (rest[0] not in COMMANDS and rest[0] not in ("-h", "--help", "--version")):
        argv = ["render", *argv]  # `warp-sshao` alone (or with a scene) renders
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        return COMMANDS[args.command][0].run(args)
    except InputError as e:
        if debug:
            raise
        print(f"warp-sshao: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # pragma: no cover
        return 1
    except Exception as e:  # internal failure: one line, no traceback unless --debug
        if debug:
            raise
        print(f"warp-sshao: internal error: {e.__class__.__name__}: {e} (rerun with --debug for a traceback)",
              file=sys.stderr)
        return 1
