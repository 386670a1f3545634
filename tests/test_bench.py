"""``warp-sshao bench`` on a tiny image: the JSON contract issue 6 asks for, the README section it
rewrites, and its input errors. (Timings are never asserted: benchmarks are commands.)"""
import json

import pytest

from warp_sshao.cli.main import main

STAGES = {"raster", "resolve", "exit_layer", "ssao", "sshao", "ssdo", "filter", "shade", "frame_ssao", "frame_sshao",
          "frame_sshao_indirect", "frame_sshao_bitmask", "frame_sshao_bitmask_indirect", "frame_sshao_temporal",
          "frame_sshao_bitmask_temporal"}


def run(*args):
    from warp_sshao.runtime import parallel

    try:
        return main(list(args))
    finally:
        parallel.set_threads(None)


def test_bench_json_and_readme(tmp_path, capsys):
    out = tmp_path / "bench.json"
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- bench:begin -->\nold\n<!-- bench:end -->\noutro\n")
    assert run("bench", "--width", "32", "--height", "24", "--samples", "4", "--bands", "2", "--repeat", "1",
               "--gt-rays", "16", "--threads", "2", "--json", str(out), "--readme", str(readme)) == 0
    d = json.loads(out.read_text())
    assert d["device"] == "cpu" and d["threads"] == 2
    from warp_sshao.runtime import parallel
    assert d["isa"] == parallel.HOST_ISA and d["lanes"] == parallel.cpu_lanes()
    assert d["settings"] | {"width": 32, "height": 24, "samples": 4, "bands": 2, "repeat": 1} == d["settings"]
    assert STAGES <= set(d["stages_ms"]) and all(v > 0 or k == "shade" for k, v in d["stages_ms"].items())
    ms = d["stages_ms"]
    assert d["ratios"]["sshao_over_ssao"] == pytest.approx(ms["sshao"] / ms["ssao"])
    assert d["ratios"]["exit_layer_over_raster"] == pytest.approx(ms["exit_layer"] / ms["raster"])
    assert d["ratios"]["frame_indirect_over_frame_sshao"] == pytest.approx(ms["frame_sshao_indirect"] / ms["frame_sshao"])
    assert d["ratios"]["frame_bitmask_temporal_over_frame_bitmask"] == pytest.approx(
        ms["frame_sshao_bitmask_temporal"] / ms["frame_sshao_bitmask"])
    assert d["raster_stress_ms"] > 0 and d["stress_triangles"] > 1_000_000
    assert d["thread_speedup"] > 0 and set(d["host_speedup"]) == {"compute", "stream"}
    assert d["gt_mrays_per_s"] > 0
    assert "embree_mrays_per_s" in d  # null where embreex is missing
    table = capsys.readouterr().out
    assert "sshao/ssao (sampling kernels)" in table and "thread speedup" in table and "one bounce" in table
    assert "--visibility bitmask (the default)" in table
    text = readme.read_text()
    assert text.startswith("intro\n<!-- bench:begin -->\n") and text.endswith("<!-- bench:end -->\noutro\n")
    assert "old" not in text and "frame_sshao" in text


def test_bench_equal_error(tmp_path, capsys):
    """Embree's run reaches the estimator's RMSE against the truth, and the speedup is the ratio of
    the two times."""
    out = tmp_path / "bench.json"
    assert run("bench", "corner", "--width", "24", "--height", "16", "--samples", "4", "--repeat", "1", "--gt-rays", "4",
               "--equal-error", "--estimators", "sshao", "--truth-rays", "64", "--json", str(out)) == 0
    e = json.loads(out.read_text())["equal_error"]
    r = e["estimators"]["sshao"]
    assert e["best"] == "sshao" and list(e["estimators"]) == ["sshao"] and e["truth_rays_per_pixel"] == 64
    assert 0 < r["rmse"] < 0.5 and r["embree_rays_per_pixel"] >= 1 and r["embree_rmse"] <= r["rmse"]
    assert json.loads(out.read_text())["equal_error_speedup_vs_embree"] == pytest.approx(r["embree_ms"] / r["frame_ms"])
    assert "equal_error_speedup_vs_embree" in capsys.readouterr().out


@pytest.mark.parametrize("args, expected", [
    (["--equal-error", "--estimators", "gt"], "--estimators: expected"),
    (["--equal-error", "--truth-rays", "0"], "--truth-rays: expected 1..65536"),
    (["--repeat", "0"], "--repeat: expected 1..1000"),
    (["--width", "0"], "--width: expected 1..16384"),
    (["--samples", "0"], "samples"),
    (["--json", "out.txt"], "out.txt"),
])
def test_bench_bad_input_one_line(tmp_path, capsys, monkeypatch, args, expected):
    monkeypatch.chdir(tmp_path)
    assert run("bench", *args) != 0
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
