"""The validation study as a graph of tasks on ``dask.distributed``: one task per truth image (a
ground-truth and a reference trace of one scene and camera, written to the store's truth folder) and
one per cell (a render and its errors against that truth) depending on it.

The tasks pass file names, not images: a truth is read back from its ``.npz`` by the cells that need
it, so the folder given as ``--out`` must be visible at the same path to every worker (any local
cluster; a shared file system for workers on other machines). The driving process alone writes rows
to the store, as each cell finishes.

``workers=1`` without a scheduler runs the same task functions in this process, one after another.
"""
from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass, field

_WORKER: dict = {}  # per process: the Warp setup, loaded scenes, the truths last read


@dataclass
class Cell:
    """One row to compute: its store key, the key and job of the truth it needs, its own job."""
    key: str
    truth: str
    truth_job: dict
    job: dict = field(default_factory=dict)


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _setup(job: dict):
    """Warp in this process, once: the job's device and kernel threads, the same code as the client."""
    from ..errors import InputError
    from .store import code_version

    want = (job["device"], job["threads"])
    if _WORKER.get("setup") != want:
        import warp as wp

        from ..runtime.parallel import quiet_warp, set_threads

        if job["code"] != code_version():
            raise InputError(f"--scheduler: a worker runs warp_sshao {code_version()}, the command {job['code']} "
                             f"(install the same code on every worker)")
        from ..errors import capture_native_stderr

        quiet_warp()
        with capture_native_stderr():  # Warp's "no CUDA driver" line on a CPU worker is noise
            wp.init()
        set_threads(job["threads"])
        _WORKER.update(setup=want, device=wp.get_device(job["device"]))
    return _WORKER["device"]


def _scene(job: dict):
    """The job's scene and its uploaded geometry, loaded once per process."""
    from ..errors import InputError
    from ..render.raster import upload
    from ..scene.files import load_scene
    from .store import scene_hash

    scenes = _WORKER.setdefault("scenes", {})
    if job["scene_hash"] not in scenes:
        scene = load_scene(job["spec"])
        if scene_hash(scene) != job["scene_hash"]:
            raise InputError(f"scene '{job['spec']}': its files differ on this worker from the command's")
        scenes.clear()  # one scene at a time: a worker's cells come mostly in scene order
        scenes[job["scene_hash"]] = (scene, upload(scene, 0.0, device=_WORKER["device"]))
    return scenes[job["scene_hash"]]


@functools.lru_cache(maxsize=4)
def _truth(path: str) -> dict:
    from pathlib import Path

    from ..errors import InputError
    from .store import load_truth

    if not Path(path).is_file():
        raise InputError(f"--out: the truth image '{path}' is not visible on this worker (with --scheduler, "
                         f"--out must be on a file system every worker sees at the same path)")
    return load_truth(path)


def truth_task(job: dict) -> str:
    """Trace the truth of one scene and camera into ``job["path"]`` (unless it is there); its path."""
    from pathlib import Path

    from ..scene.camera import camera_from_dict
    from .store import save_truth
    from .validate import trace_truth

    if not Path(job["path"]).is_file():
        device = _setup(job)
        scene, dscene = _scene(job)
        truth = trace_truth(scene, camera_from_dict(job["camera"], "camera"), job["gt_rays"], device, False,
                            dscene=dscene)
        save_truth(Path(job["path"]), truth)
    return job["path"]


def cell_task(job: dict, truth_path: str) -> dict:
    """One row: a render with ``job["settings"]`` against the truth at `truth_path` (or, for the
    ``gt<L>`` rows, the truth's own band-limiting error), with the row's identity ``job["meta"]``."""
    from pathlib import Path

    from ..scene.camera import camera_from_dict
    from ..settings import Settings
    from .store import save_npz
    from .validate import band_limit_row, evaluate_row

    truth = _truth(truth_path)
    if job["settings"] is None:
        row = band_limit_row(truth, job["bands"])
    else:
        device = _setup(job)
        scene, dscene = _scene(job)
        row, res = evaluate_row(scene, camera_from_dict(job["camera"], "camera"), Settings(**job["settings"]),
                                {**truth, "dscene": dscene}, device, job["repeat"])
        if job.get("image"):
            save_npz(Path(job["image"]), {"rgb": res.rgb.numpy()})
    row.update(job["meta"])
    return row


@contextlib.contextmanager
def client_for(scheduler: str | None, workers: int, echo=print):
    """A ``dask.distributed`` client: of the cluster at `scheduler`, or of a ``LocalCluster`` of
    `workers` processes (one task thread each) started here and closed afterwards; None for one
    worker and no scheduler (the tasks then run in this process)."""
    if scheduler is None and workers == 1:
        yield None
        return
    import logging

    from dask.distributed import Client, LocalCluster

    from ..errors import InputError

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError, TypeError) as e:
            why = " ".join(str(e).split())[:200]
            raise InputError(f"--scheduler '{scheduler}': no Dask scheduler answered there ({why})") from None
        with client:
            echo(f"dask: scheduler {scheduler}, {len(client.scheduler_info().get('workers', {}))} workers, "
                 f"dashboard {client.dashboard_link}")
            yield client
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, silence_logs=logging.ERROR) as cluster:
        with Client(cluster) as client:
            echo(f"dask: local cluster of {workers} workers, dashboard {client.dashboard_link}")
            yield client


def run_cells(cells: list[Cell], store, client, progress: bool, desc: str = "validate") -> dict:
    """Compute the cells whose keys `store` lacks, committing each row as it finishes. Truths already
    on disk are read, not traced again. Returns the counts ("truths", "cells") and wall seconds
    ("truth_s", "cell_s"; with a cluster, where the two overlap, "truth_s" is when the last truth
    finished)."""
    import time

    from tqdm import tqdm

    done = store.keys()
    todo, seen = [], set()
    for c in cells:
        if c.key not in done and c.key not in seen:
            seen.add(c.key)
            todo.append(c)
    truths = {}
    for c in todo:
        truths.setdefault(c.truth, c.truth_job)
    t0 = time.perf_counter()
    times = {"truths": len(truths), "cells": len(todo), "truth_s": 0.0}
    with tqdm(total=len(truths) + len(todo), desc=desc, disable=not progress, leave=False) as bar:
        if client is None:
            paths = {}
            for k, job in truths.items():
                paths[k] = truth_task(job)
                bar.update()
            times["truth_s"] = time.perf_counter() - t0
            for c in todo:
                store.put(c.key, cell_task(c.job, paths[c.truth]))
                bar.update()
            times["cell_s"] = time.perf_counter() - t0 - times["truth_s"]
            return times
        from dask.distributed import as_completed

        tf = {k: client.submit(truth_task, job, key=f"truth-{k}", pure=False) for k, job in truths.items()}
        cf = {client.submit(cell_task, c.job, tf[c.truth], key=f"cell-{c.key}", pure=False): c.key for c in todo}
        futures = as_completed([*tf.values(), *cf], with_results=True)
        left = len(tf)
        try:
            for fut, result in futures:
                if fut in cf:
                    store.put(cf[fut], result)
                else:
                    left -= 1
                    if not left:
                        times["truth_s"] = time.perf_counter() - t0
                bar.update()
        except BaseException:
            client.cancel([*tf.values(), *cf])
            raise
    times["cell_s"] = time.perf_counter() - t0 - times["truth_s"]
    return times
