"""Peak RSS of real renders against the memory estimate the CLI makes before building meshes.

    python tools/memory_check.py [--folder /tmp/memcheck] [--ply 100000 1000000 5000000] [--no-shapes]

For each input (the built-in shapes as one-mesh scene files, and binary PLY grids of about the given
triangle counts, generated once into the folder) it runs ``warp-sshao render INPUT --width 64
--height 48`` in a child process, reads the child's peak RSS (ru_maxrss) and prints it beside
``options.estimate_peak_bytes`` of the declared sizes. The estimate should bound the peak from above
and stay below twice the peak.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

SHAPES = {
    "box": 'shape = "box"',
    "plane-1024": 'shape = "plane"\nsubdivisions = 1024',
    "sphere-1024": 'shape = "sphere"\nsegments = 1024',
    "sphere-1024-moved": 'shape = "sphere"\nsegments = 1024\ntranslate = [0.5, 0, 0]\nrotate_deg = [10, 20, 30]',
    "cylinder-4096": 'shape = "cylinder"\nsegments = 4096',
    "torus-2048": 'shape = "torus"\nsegments = 2048',
}


def grid_ply(path: Path, triangles: int) -> int:
    """A binary little-endian PLY heightfield grid of about `triangles` triangles; returns the count."""
    cells = max(1, int(round(math.sqrt(triangles / 2))))
    n = cells + 1
    t = np.linspace(-1.0, 1.0, n)
    zz, xx = np.meshgrid(t, t, indexing="ij")
    v = np.stack([xx.ravel(), 0.1 * np.sin(3 * xx.ravel()) * np.cos(3 * zz.ravel()), zz.ravel()], 1).astype("<f4")
    a = (np.arange(cells)[:, None] * n + np.arange(cells)[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + n, a + n + 1], 1), np.stack([a, a + n + 1, a + 1], 1)]).astype("<i4")
    rec = np.empty(len(f), dtype=[("k", "u1"), ("i", "<i4", 3)])
    rec["k"], rec["i"] = 3, f
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode())
        fh.write(v.tobytes())
        fh.write(rec.tobytes())
    return len(f)


def peak_rss(args: list[str]) -> int:
    code = ("import resource, subprocess, sys; "
            "r = subprocess.run([sys.executable, '-m', 'warp_sshao', *sys.argv[1:]]); "
            "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024)")
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    rc, peak = r.stdout.split()[-2:]
    if rc != "0":
        raise SystemExit(f"render failed: {' '.join(args)}\n{r.stderr}")
    return int(peak)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folder", default="/tmp/memcheck", help="where the inputs are generated (default /tmp/memcheck)")
    ap.add_argument("--ply", type=int, nargs="*", default=[100_000, 1_000_000, 5_000_000],
                    help="PLY triangle counts (default 100000 1000000 5000000)")
    ap.add_argument("--no-shapes", action="store_true", help="skip the shapes")
    args = ap.parse_args()
    from warp_sshao.cli.options import estimate_peak_bytes
    from warp_sshao.scene.files import declared_meshes

    folder = Path(args.folder)
    folder.mkdir(parents=True, exist_ok=True)
    inputs = []
    if not args.no_shapes:
        for name, body in SHAPES.items():
            p = folder / f"{name}.toml"
            p.write_text(f"[[mesh]]\n{body}\n")
            inputs.append((name, p))
    for n in args.ply:
        p = folder / f"grid_{n}.ply"
        if not p.exists():
            grid_ply(p, n)
        inputs.append((p.name, p))
    print(f"{'input':22s} {'triangles':>10s} {'peak MiB':>9s} {'estimate MiB':>12s} {'est/peak':>8s}  holds")
    ok = True
    for name, p in inputs:
        declared = declared_meshes(p)
        est = estimate_peak_bytes(declared, 64 * 48)
        peak = peak_rss(["render", str(p), "--width", "64", "--height", "48", "--out", str(folder / "x.png"),
                         "--quiet"])
        holds = peak <= est < 2 * peak
        ok &= holds
        tris = sum(m.triangles for m in declared)
        print(f"{name:22s} {tris:10d} {peak / 2**20:9.0f} {est / 2**20:12.0f} {est / peak:8.2f}  {holds}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
