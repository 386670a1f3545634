"""Command line: ``warp-sshao render|validate|inspect|bench|scenes``. Thin: parsing, validation at the
boundary, progress and summaries; the work is in the library. Heavy imports stay inside commands.

Exit codes: 0 success, 2 bad input (one line on stderr; also a full disk and memory the machine does
not have), 1 internal failure, 3 a claim of ``validate --strict`` does not hold, 128 + the signal
when interrupted (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys

from .. import __version__
from ..errors import InputError
from . import bench, inspect, render, scenes, validate
from .options import one_line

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
        message = _shorten(" ".join(str(message).split()))
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see '{self.prog} --help')\n")


def _shorten(text: str, limit: int = 400) -> str:
    return text if len(text) <= limit else f"{text[:limit // 2]}...({len(text) - limit} characters)...{text[-limit // 2:]}"


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP, raised in the main thread so that every ``atomic_output`` and
    thread pool unwinds as for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def _on_signal(signum, _frame):
    from ..io import remove_temp_files

    remove_temp_files()  # first: a second signal during the unwinding must not leave one behind
    raise Interrupted(signum)


def _install_signal_handlers() -> dict:
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    saved = {}
    for sig in _SIGNALS:
        try:
            saved[sig] = signal.signal(sig, _on_signal)
        except (OSError, ValueError):  # pragma: no cover
            pass
    return saved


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
    saved = _install_signal_handlers()
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt as e:  # also during the imports and parsing before a command runs
        signum = getattr(e, "signum", signal.SIGINT)
        how = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
        # a command that keeps finished work (validate's results store) says what it kept
        print(f"warp-sshao: {how}; {getattr(e, 'kept', 'no output written')}", file=sys.stderr)
        if as_program:
            _exit_now_if_busy(128 + signum)
        return 128 + signum
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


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
    import warnings

    parser = _build_parser()
    rest = [a for a in argv if a != "--debug"]
    if not rest or (rest[0] not in COMMANDS and rest[0] not in ("-h", "--help", "--version")):
        argv = ["render", *argv]  # `warp-sshao` alone (or with a scene) renders
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        with warnings.catch_warnings():
            if not debug:  # the inputs are validated; a library's RuntimeWarning is not the user's to read
                warnings.simplefilter("ignore")
            return COMMANDS[args.command][0].run(args)
    except InputError as e:
        if debug:
            raise
        print(f"warp-sshao: error: {one_line(e)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # pragma: no cover
        return 1
    except MemoryError:
        if debug:
            raise
        print("warp-sshao: error: out of memory: this machine (or its memory limit) cannot hold the render; "
              "use a smaller --width/--height or fewer triangles", file=sys.stderr)
        return 2
    except Exception as e:  # internal failure: one line, no traceback unless --debug
        from ..io import disk_error_text

        if debug:
            raise
        why = disk_error_text(e)
        if why:  # the user's disk (a write outside atomic_output: validate's report, a bench JSON)
            name = getattr(e, "filename", None)
            print(f"warp-sshao: error: {why}" + (f" writing '{one_line(name)}'" if name else ""), file=sys.stderr)
            return 2
        print(f"warp-sshao: internal error: {e.__class__.__name__}: {one_line(e)} (rerun with --debug for a traceback)",
              file=sys.stderr)
        return 1
