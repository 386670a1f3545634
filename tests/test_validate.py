"""``validate`` with the slice-walk estimators: fetch budgets, the issue-15 claims from rows, bad input
and a tiny end-to-end run (rows, Pareto plot)."""
import csv
import math
import subprocess
import sys

import pytest

from warp_sshao.errors import InputError
from warp_sshao.settings import Settings
from warp_sshao.study.validate import check_fetches, horizon_claims, slice_split


def test_slice_split_reads_the_budget():
    one = ((2, (1, 1)), (8, (1, 4)), (16, (1, 8)), (32, (1, 16)), (64, (2, 16)), (2048, (64, 16)))
    two = ((2, (1, 1)), (6, (1, 3)), (8, (2, 2)), (16, (2, 4)), (32, (2, 8)), (64, (2, 16)), (128, (4, 16)))
    for method, cases in (("sshao_bitmask", one), ("sshao_horizon", two)):
        for fetches, want in cases:
            assert slice_split(fetches, method) == want, (method, fetches)
            slices, steps = want
            assert 2 * slices * steps == fetches
    s = Settings(visibility="horizon")
    assert slice_split(16, "sshao_horizon") == (s.slices, s.steps) == (2, 4)
    check_fetches([2, 8, 24, 32, 96])
    for bad in (7, 0, 48, 4096):
        with pytest.raises(InputError, match="--fetches"):
            check_fetches([bad])


def _row(scene, method, psnr, ms, rgb=0.02, fetches=16, samples="-"):
    s = Settings()
    walk = slice_split(fetches) if method != "ssao" else ("-", "-")
    return dict(scene=scene, method=method, samples=samples, bands=3, filter="on", distances=s.distances,
                range_check=True, slices=walk[0], steps=walk[1], fetches=fetches, ao_psnr=psnr, rgb_rmse=rgb,
                sample_ms=ms)


def test_summary_rows_keep_one_row_per_estimator_and_the_truth():
    from warp_sshao.study.validate import summary_rows

    rows = [dict(_row("corner", m, 30.0, 1.0, samples=16 if m == "ssao" else "-"), bands=b)
            for m in ("ssao", "gtao", "sshao_bitmask") for b in (1, 2, 3, 4)]
    rows.append(dict(_row("corner", "gt3", math.inf, math.nan), filter="-"))
    assert [r["method"] for r in summary_rows(rows)] == ["ssao", "gtao", "sshao_bitmask", "gt3"]


def test_horizon_claims_decide_from_the_rows():
    rows = [_row("figure1", "ssao", 20.0, 10.0, rgb=0.03, samples=16), _row("corner", "ssao", 26.0, 10.0, samples=16),
            _row("figure1", "sshao_bitmask", 30.0, 20.0, rgb=0.02), _row("corner", "sshao_bitmask", 37.0, 20.0),
            _row("figure1", "sshao_bitmask", 23.5, 9.0, fetches=8),
            _row("corner", "sshao_bitmask", 28.0, 9.0, fetches=8),
            _row("figure1", "gtao", 27.0, 20.0), _row("corner", "gtao", 25.0, 20.0)]
    claims = {c["claim"].split(":")[0].split(" at")[0]: c for c in horizon_claims(rows)}
    assert claims["sshao_bitmask"]["holds"] and "mean 33.50" in claims["sshao_bitmask"]["measured"]
    assert not claims["gtao"]["holds"]  # corner 25 < 26
    assert claims["figure1"]["holds"] and "0.667x" in claims["figure1"]["measured"]
    eq = claims["equal time"]
    assert "figure1 +3.50 dB (8 fetches)" in eq["measured"] and "corner +2.00 dB" in eq["measured"]
    assert not eq["holds"]


def test_validate_rejects_unknown_methods_and_budgets(tmp_path):
    for args, frag in ((["--methods", "ssao,hbao"], "--methods"), (["--fetches", "48"], "--fetches")):
        r = subprocess.run([sys.executable, "-m", "warp_sshao", "validate", "corner", "--out", "val", *args],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
        lines = r.stderr.splitlines()
        assert r.returncode == 2 and len(lines) == 1 and frag in lines[0], r.stderr
        assert not (tmp_path / "val").exists()


def test_validate_runs_the_slice_walks(tmp_path):
    r = subprocess.run([sys.executable, "-m", "warp_sshao", "validate", "corner", "--out", "val", "--width", "24",
                        "--height", "16", "--gt-rays", "8", "--methods", "ssao,sshao,sshao_bitmask,gtao", "--samples", "16",
                        "--fetches", "8,16", "--bands", "3", "--repeat", "1", "--quiet", "--workers", "1"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(tmp_path / "val" / "results.csv")))
    walks = {(x["method"], x["filter"], x["fetches"]): x for x in rows if x["method"] in ("sshao_bitmask", "gtao")}
    # gtao (no SH vectors) on and off, and so sshao_bitmask, whose low-pass is off by default (its blur
    # is "on", its "lowpass" is "off"), each at both budgets; the points' sshao (low-pass on) all four
    assert len(walks) == 2 * 2 + 2 * 2 and len(rows) == len({tuple(x.values()) for x in rows})
    assert sorted(x["filter"] for x in rows if x["method"] == "sshao") == ["blur", "lowpass", "off", "on"]
    x = walks["sshao_bitmask", "on", "16"]
    assert (x["visibility"], x["slices"], x["steps"], x["samples"]) == ("bitmask", "1", "8", "-")
    assert walks["gtao", "on", "8"]["steps"] == "4"
    assert (tmp_path / "val" / "pareto_corner.png").stat().st_size > 1000
    assert "sshao_bitmask at its defaults" in r.stdout
