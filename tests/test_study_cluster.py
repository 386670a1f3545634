"""``validate`` on Dask with its results store: the same rows on one and two workers and through a
scheduler the test starts, a SIGKILLed run resumed without a lost or repeated row, store keys,
--fresh, [[camera]] views and --views rings, --tune on a tiny study, and bad cluster options."""
import csv
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from warp_sshao.settings import Settings
from warp_sshao.study.store import cell_key, scene_hash, truth_key

TINY = ["corner", "--width", "24", "--height", "18", "--gt-rays", "16", "--methods", "ssao,sshao_bitmask",
        "--samples", "4,16", "--fetches", "8,16", "--bands", "1,3", "--repeat", "1", "--quiet"]
# ssao: samples x bands x 2 filters; sshao_bitmask: fetches x bands x 2 (its low-pass is off by
# default, so "blur" is "on" and "lowpass" is "off"); gt1, gt3
ROWS = 2 * 2 * 2 + 2 * 2 * 2 + 2
ACCURACY = ["ao_rmse", "ao_psnr", "sht_rel_l2", "rgb_rmse", "rgb_psnr", "ssim", "flip", "ref_rgb_rmse"]


def validate(*args, cwd, timeout=300):
    return subprocess.run([sys.executable, "-m", "warp_sshao", "validate", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def rows(folder):
    return list(csv.DictReader(open(folder / "results.csv")))


def accuracy(folder):
    """Each row's identity and accuracy columns (timing columns differ from run to run)."""
    return [tuple(v for k, v in r.items() if not k.endswith("_ms")) for r in rows(folder)]


def stored(folder):
    """The store's rows by key, accuracy columns at full precision (repr: NaN equals NaN)."""
    with sqlite3.connect(folder / "store.sqlite") as db:
        return {k: {c: repr(json.loads(r)[c]) for c in ACCURACY} for k, r in db.execute("SELECT key, row FROM cells")}


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("one")
    r = validate(*TINY, "--workers", "1", "--out", "B", cwd=cwd)
    assert r.returncode == 0, r.stderr
    return cwd / "B"


def test_two_workers_give_the_rows_of_one(one_worker, tmp_path):
    r = validate(*TINY, "--workers", "2", "--out", "A", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    a, b = accuracy(tmp_path / "A"), accuracy(one_worker)
    assert len(b) == ROWS and a == b
    assert stored(tmp_path / "A") == stored(one_worker)  # bit for bit, not only as printed
    assert {x["view"] for x in rows(one_worker)} == {"0"}


def _stored_count(out) -> int:
    try:
        with sqlite3.connect(f"file:{out}/store.sqlite?mode=ro", uri=True) as db:
            return db.execute("SELECT count(*) FROM cells").fetchone()[0]
    except sqlite3.Error:  # not created yet
        return 0


def test_ctrl_c_says_in_one_line_what_the_store_keeps(tmp_path):
    out = tmp_path / "I"
    p = subprocess.Popen([sys.executable, "-m", "warp_sshao", "validate", *TINY, "--workers", "1", "--out", str(out)],
                         cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while p.poll() is None and time.time() < deadline and not _stored_count(out):
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=120)[1]
    assert p.returncode == 130, err
    lines = [line for line in err.splitlines() if line.startswith("warp-sshao:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    kept = _stored_count(out)
    assert 0 < kept < ROWS and lines[0] == (f"warp-sshao: interrupted; {kept} finished cells are kept in "
                                            f"{out / 'store.sqlite'}; the same command resumes"), err


def test_a_killed_run_resumes_without_a_lost_or_repeated_row(one_worker, tmp_path):
    out = tmp_path / "C"
    p = subprocess.Popen([sys.executable, "-m", "warp_sshao", "validate", *TINY, "--workers", "2", "--out", str(out)],
                         cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stored, deadline = 0, time.time() + 240
    try:
        while p.poll() is None and time.time() < deadline:
            stored = _stored_count(out)
            if stored:
                break
            time.sleep(0.01)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the command, its cluster's nannies and workers
        p.wait()
    assert p.returncode == -signal.SIGKILL and 0 < stored < ROWS, (p.returncode, stored)
    r = validate(*TINY[:-1], "--workers", "2", "--out", "C", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "resuming:" in r.stdout, r.stdout
    got = accuracy(out)
    assert got == accuracy(one_worker) and len(set(got)) == len(got) == ROWS
    with sqlite3.connect(out / "store.sqlite") as db:
        assert db.execute("SELECT count(*) FROM cells").fetchone()[0] == ROWS


def test_a_cluster_started_here_runs_a_tiny_study(one_worker, tmp_path):
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        r = validate(*TINY, "--scheduler", cluster.scheduler_address, "--out", "D", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert accuracy(tmp_path / "D") == accuracy(one_worker) and stored(tmp_path / "D") == stored(one_worker)


def test_resume_reads_the_store_and_fresh_recomputes(one_worker, tmp_path):
    out = tmp_path / "E"
    shutil.copytree(one_worker, out)
    with sqlite3.connect(out / "store.sqlite") as db:  # a marked row: shows whether it was recomputed
        key, text = db.execute("SELECT key, row FROM cells LIMIT 1").fetchone()
        db.execute("UPDATE cells SET row = ? WHERE key = ?", (json.dumps({**json.loads(text), "rgb_rmse": 99.0}), key))
    r = validate(*TINY[:-1], "--workers", "1", "--out", "E", cwd=tmp_path)
    assert r.returncode == 0 and f"resuming: {ROWS} of {ROWS}" in r.stdout, r.stdout + r.stderr
    assert sum(x["rgb_rmse"] == "99" for x in rows(out)) == 1
    r = validate(*TINY, "--workers", "1", "--fresh", "--out", "E", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert accuracy(out) == accuracy(one_worker)


def test_store_keys_follow_settings_camera_and_scene_files(tmp_path):
    from warp_sshao.scene.files import load_scene

    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scene_file = tmp_path / "s.toml"
    scene_file.write_text('[[mesh]]\nfile = "m.obj"\n')
    h = scene_hash(load_scene(scene_file))
    cam = load_scene("corner").camera
    t = truth_key(h, cam, 16, "cpu")
    assert t == truth_key(h, cam, 16, "cpu")
    assert len({t, truth_key(h, cam, 32, "cpu"), truth_key(h, cam.with_size(24, 18), 16, "cpu")}) == 3
    s = Settings()
    keys = {cell_key(t, "ssao", s, 1), cell_key(t, "ssao", s.with_(thickness="1R"), 1),
            cell_key(t, "ssao", s.with_(lowpass_sigma_deg=4.0), 1), cell_key(t, "gtao", s, 1)}
    assert len(keys) == 4 and cell_key(t, "ssao", Settings(), 1) in keys
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\n")  # a referenced mesh changes
    h2 = scene_hash(load_scene(scene_file))
    scene_file.write_text('[[mesh]]\nfile = "m.obj"\nalbedo = [0.5, 0.5, 0.5]\n')  # the scene file changes
    assert len({h, h2, scene_hash(load_scene(scene_file))}) == 3


def test_scene_cameras_and_view_rings(tmp_path):
    from warp_sshao.errors import InputError
    from warp_sshao.scene.camera import ring_views
    from warp_sshao.scene.files import load_scene

    body = '[[mesh]]\nshape = "box"\n'
    cams = ('[[camera]]\neye = [0, 1, 3]\ntarget = [0, 0, 0]\nfov_y_deg = 40\n'
            '[[camera]]\neye = [3, 1, 0]\ntarget = [0, 0, 0]\nfov_y_deg = 40\n')
    (tmp_path / "two.toml").write_text(body + cams)
    s = load_scene(tmp_path / "two.toml", width=24, height=18)
    assert [c.eye for c in s.views] == [(0, 1, 3), (3, 1, 0)] and s.camera == s.views[0]
    assert {(c.width, c.height) for c in s.views} == {(24, 18)}
    assert len(load_scene("corner").views) == 1
    (tmp_path / "bad.toml").write_text(body + cams + "[[camera]]\neye = [1, 1, 1]\ntarget = [0, 0, 0]\nfov = 3\n")
    with pytest.raises(InputError, match=r"camera\[2\]\.fov"):
        load_scene(tmp_path / "bad.toml")
    c = s.camera
    centre = np.array([0.0, 0.5, 0.0])
    ring = ring_views(c, centre, 4)
    assert ring[0] == c and len(ring) == 4
    for v in ring:
        e = np.subtract(v.eye, centre)
        assert np.isclose(np.linalg.norm(e), np.linalg.norm(np.subtract(c.eye, centre)))
        assert np.isclose(e[1], c.eye[1] - centre[1])  # the same elevation
    assert np.allclose(ring[1].eye, (3, 1, 0)) and np.allclose(ring[2].eye, (0, 1, -3))


def test_tune_writes_the_train_test_table(tmp_path):
    r = validate("corner", "--tune", "--views", "2", "--methods", "ssao", "--width", "24", "--height", "18",
                 "--gt-rays", "16", "--workers", "1", "--quiet", "--out", "T", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (row,) = list(csv.DictReader(open(tmp_path / "T" / "tune.csv")))
    assert row["method"] == "ssao" and row["objective"] == "ao_rmse" and "blur" in row["tuned"]
    # the search starts from the defaults and keeps a value only when it is better on the training views
    assert float(row["train_tuned"]) <= float(row["train_default"])
    assert np.isclose(float(row["gap"]), float(row["test_tuned"]) - float(row["train_tuned"]), atol=1e-5)
    assert "## Held-out tuning" in (tmp_path / "T" / "tune.md").read_text()
    assert (tmp_path / "T" / "report.md").read_text().count("## Held-out tuning") == 1


@pytest.mark.parametrize("args, frag", [(["--workers", "0"], "--workers"), (["--views", "0"], "--views"),
                                        (["--tune", "--views", "1"], "--views"),
                                        (["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers"),
                                        (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler 'tcp://127.0.0.1:9'")])
def test_bad_cluster_options_are_one_line_and_write_nothing(tmp_path, args, frag):
    r = validate(*TINY, *args, "--out", "bad", cwd=tmp_path, timeout=120)
    lines = r.stderr.splitlines()
    assert r.returncode == 2 and len(lines) == 1 and frag in lines[0], r.stderr
    assert not (tmp_path / "bad").exists()
