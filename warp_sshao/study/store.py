"""The validation study's results store: one SQLite file under the output folder, and the truth images
cached beside it, each keyed by everything that determines it.

SQLite rather than Parquet or DuckDB: the store takes one small row at a time from a run that may be
killed at any moment, which is what SQLite's transactions are for (a row is committed whole or not at
all, and WAL mode lets a reader look while a run writes); Parquet files are written whole, so a row
per file would leave thousands of files, and DuckDB is one more dependency for the same guarantee.
Only the process that drives the run writes, so there is one writer at a time.

A cell's key is the SHA-256 of a canonical JSON document: the scene's content hash (the bytes of its
scene file and of every file it refers to), the camera, the method, every setting, the image size,
the truth's rays, the timing repetitions, the device and the code version (the package version and a
hash of the package's source files). Any change to one of them is a new key, so a stale row is never
reused; rows of other keys stay in the store and are simply not reported.
"""
from __future__ import annotations

import functools
import hashlib
import json
import sqlite3
from dataclasses import asdict
from pathlib import Path

STORE_NAME = "store.sqlite"
TRUTH_DIR = "truth"  # <key>.npz: one ground-truth and reference trace
IMAGE_DIR = "images"  # <key>.npz: the shaded image of a cell that the image grids show


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The package version and a hash of every source and data file of the package."""
    from .. import __version__

    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.suffix in (".py", ".toml", ".obj", ".ply", ".exr") and "__pycache__" not in f.parts:
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return f"{__version__}+{h.hexdigest()[:16]}"


def scene_hash(scene) -> str:
    """Hash of what a scene was read from: its files' bytes (scene file, meshes, environment); a
    scene built in Python (no files) by its name, its code being part of the code version."""
    h = hashlib.sha256(scene.name.encode())
    for f in scene.files:
        h.update(b"\0" + Path(f).read_bytes())
    return h.hexdigest()


def digest(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def truth_key(scene_digest: str, camera, gt_rays: int, device: str) -> str:
    return digest({"kind": "truth", "scene": scene_digest, "camera": camera.to_json_dict(), "gt_rays": gt_rays,
                   "device": device, "code": code_version()})


def cell_key(truth: str, method: str, settings, repeat: int) -> str:
    """A cell's key: its truth's key (scene, camera, size, rays, device, code), the method and every setting."""
    return digest({"kind": "cell", "truth": truth, "method": method, "settings": asdict(settings) if settings else None,
                   "repeat": repeat})


class Store:
    """The rows of finished cells, one committed transaction each (``put``)."""

    def __init__(self, folder: Path, fresh: bool = False):
        self.folder = Path(folder).resolve()  # workers run elsewhere: every path they get is absolute
        self.path = self.folder / STORE_NAME
        if fresh:
            for p in (self.path, self.path.with_name(STORE_NAME + "-wal"), self.path.with_name(STORE_NAME + "-shm")):
                p.unlink(missing_ok=True)
            for sub in (TRUTH_DIR, IMAGE_DIR):
                for f in (self.folder / sub).glob("*.npz"):
                    f.unlink()
        for sub in (TRUTH_DIR, IMAGE_DIR):
            (self.folder / sub).mkdir(exist_ok=True)
            for f in (self.folder / sub).glob(".*.npz.tmp"):  # left by a killed run (io.atomic_output's names)
                f.unlink(missing_ok=True)
        self.db = sqlite3.connect(self.path, timeout=30.0)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")  # a committed row survives a power cut too
        self.db.execute("CREATE TABLE IF NOT EXISTS cells (key TEXT PRIMARY KEY, row TEXT NOT NULL)")
        self.db.commit()

    def keys(self) -> set[str]:
        return {k for (k,) in self.db.execute("SELECT key FROM cells")}

    def put(self, key: str, row: dict) -> None:
        """Commit one row; a key already stored keeps its row (a cell is computed once)."""
        with self.db:
            self.db.execute("INSERT OR IGNORE INTO cells (key, row) VALUES (?, ?)", (key, json.dumps(row)))

    def rows(self, keys: list[str]) -> list[dict]:
        """The stored rows of `keys`, in that order (keys not stored are left out)."""
        got = {}
        for i in range(0, len(keys), 500):
            part = keys[i:i + 500]
            got.update(self.db.execute(f"SELECT key, row FROM cells WHERE key IN ({','.join('?' * len(part))})", part))
        return [json.loads(got[k]) for k in keys if k in got]

    def truth_path(self, key: str) -> Path:
        return self.folder / TRUTH_DIR / f"{key}.npz"

    def image_path(self, key: str) -> Path:
        return self.folder / IMAGE_DIR / f"{key}.npz"

    def close(self) -> None:
        self.db.close()


def save_npz(path: Path, arrays: dict) -> None:
    """Arrays to `path`, atomically: a killed run leaves the whole file or none."""
    import numpy as np

    from ..io import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def save_truth(path: Path, truth: dict) -> None:
    arrays = {k: truth[k] for k in ("mask", "ao", "sht", "ref_rgb")}
    arrays.update({f"gt_rgb{b}": v for b, v in truth["gt_rgb"].items()})
    arrays["radius"] = truth["radius"]
    save_npz(path, arrays)


def load_truth(path: Path) -> dict:
    import numpy as np

    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    return {"mask": d["mask"], "ao": d["ao"], "sht": d["sht"], "ref_rgb": d["ref_rgb"], "radius": float(d["radius"]),
            "gt_rgb": {b: d[f"gt_rgb{b}"] for b in (1, 2, 3, 4)}}
