"""Ctrl-C (SIGINT) during a long render: the CLI exits promptly with code 130 and the one line
"interrupted; no output written", prints no traceback, and leaves neither the output nor a temporary
file behind."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

INTERRUPT_AFTER_S = 4.0
EXIT_WITHIN_S = 10.0
MESSAGE = "warp-sshao: interrupted; no output written"


class _Reader(threading.Thread):
    """Collects a pipe's bytes as they come (tqdm writes progress with \\r, not newlines)."""

    def __init__(self, pipe):
        super().__init__(daemon=True)
        self.pipe, self.chunks = pipe, []

    def run(self):
        while True:
            b = os.read(self.pipe.fileno(), 65536)
            if not b:
                return
            self.chunks.append(b)

    @property
    def text(self) -> str:
        return b"".join(self.chunks).decode(errors="replace")


def _interrupt(args, cwd, ready: str | None):
    """Start the CLI, wait INTERRUPT_AFTER_S (and, if given, until `ready` shows on stderr: the
    render proper has begun), send SIGINT; return (returncode, stdout, stderr, seconds to exit)."""
    p = subprocess.Popen([sys.executable, "-m", "warp_sshao", *args], cwd=cwd, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    out, err = _Reader(p.stdout), _Reader(p.stderr)
    out.start()
    err.start()
    t0 = time.monotonic()
    try:
        # `ready` only guards against a slow start (kernel compilation); without it, go at 30 s
        while time.monotonic() - t0 < INTERRUPT_AFTER_S or (ready and ready not in err.text
                                                            and time.monotonic() - t0 < 30.0):
            if p.poll() is not None:
                pytest.fail(f"the render ended (rc {p.returncode}) before it could be interrupted; "
                            f"make it longer.\nstdout: {out.text}\nstderr: {err.text}")
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        t1 = time.monotonic()
        try:
            p.wait(timeout=EXIT_WITHIN_S + 20)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running {EXIT_WITHIN_S + 20:.0f} s after SIGINT")
        elapsed = time.monotonic() - t1
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    out.join(5)
    err.join(5)
    return p.returncode, out.text, err.text, elapsed


def _check(rc, stdout, stderr, elapsed, folder):
    assert rc == 130, (rc, stderr)
    assert elapsed <= EXIT_WITHIN_S, f"took {elapsed:.1f} s to exit after SIGINT"
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = [l for l in stderr.replace("\r", "\n").splitlines() if l.strip()]
    assert lines[-1] == MESSAGE, stderr
    assert MESSAGE in stderr and stderr.count("warp-sshao:") == 1, stderr
    assert "wrote" not in stdout, stdout
    assert os.listdir(folder) == [], os.listdir(folder)  # no X.exr, no .X.*.tmp


def test_sigint_during_ground_truth_render(tmp_path):
    from warp_sshao.render.occlusion import METHODS

    assert "gt" in METHODS
    rc, out, err, elapsed = _interrupt(
        ["render", "figure1", "--method", "gt", "--gt-rays", "4096", "--width", "160", "--height", "120",
         "--out", "X.exr"], tmp_path, ready="rays/px")
    _check(rc, out, err, elapsed, tmp_path)


def test_sigint_during_screen_space_render(tmp_path):
    """A screen-space method runs one long Warp launch per worker thread: the process must not wait
    for those launches to finish before it exits."""
    rc, out, err, elapsed = _interrupt(
        ["render", "figure1", "--method", "sshao", "--visibility", "points", "--samples", "4096", "--width", "1600",
         "--height", "1200",
         "--out", "X.exr", "--quiet"], tmp_path, ready=None)
    _check(rc, out, err, elapsed, tmp_path)
