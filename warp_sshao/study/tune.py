"""``validate --tune``: each method's free parameters searched on training views, reported on held-out
test views (each scene's even views train, its odd views test), so that a default is never judged on
the cameras it was chosen on.

The search is a coordinate search from the current defaults: one parameter at a time, every listed
value with the others at their best so far, keeping the value of least mean error over all training
views of all scenes (``objective``: ao RMSE for the AO methods, shaded RMSE with 3 bands for the SH
methods); a tie keeps the current value. The values chosen are the defaults of settings.py
(``ESTIMATOR_DEFAULTS``), so a run from them changes nothing. Every evaluation is a cell of the
results store, so a tuning run resumes like the study. The budget stays fixed: 16 samples for the
point methods, 16 depth fetches for the slice walks (their slices x steps split is searched at that
budget).
"""
from __future__ import annotations

import csv
from pathlib import Path

BUDGET = 16  # samples of a point method, depth fetches of a slice walk
BANDS = 3
TUNE_HEADING = "## Held-out tuning"


def objective(method: str) -> str:
    """The error `method` is tuned on: that of what it estimates. The AO methods (settings.AO_METHODS)
    on ao RMSE: they shade ao x the unshadowed irradiance, and tuning that product's error trades AO
    error for it (vbao 2 x 4 slices: held-out shaded RMSE 0.02637 -> 0.02509, held-out AO PSNR 28.86
    -> 27.04 dB); the SH methods (sshao, ssdo) on the shaded RMSE."""
    from ..settings import AO_METHODS, ESTIMATORS

    return "ao_rmse" if ESTIMATORS[method][0] in AO_METHODS else "rgb_rmse"


def search_space(method: str) -> list[tuple[str, tuple]]:
    """(parameter, values) in search order; the current default is tried first, listed or not. The
    radius is not searched: R is the truth's, shared by every estimator, and a scaled estimator radius
    trades one error for another (0.75 R lowered gtao's and vbao's shaded error by raising their AO
    error: gtao held-out AO PSNR 27.17 -> 23.98 dB)."""
    from ..settings import SLICE_WALKS

    space = []
    if method in ("sshao_bitmask", "vbao"):
        space.append(("thickness", ("0.2R", "0.3R", "0.5R", "1R")))
    if method in SLICE_WALKS:
        space.append(("split", ((1, 8), (2, 4), (4, 2))))  # slices x steps, 2 x 1 x 8 = 16 fetches
    if method.startswith("sshao"):  # the low-pass acts on SH vectors; the AO methods have none
        space.append(("lowpass_sigma_deg", (0.0, 4.0, 8.0, 12.0)))
    space.append(("blur", (True, False)))
    return space


def defaults(method: str) -> dict:
    """The current defaults (settings.Settings, the method's own) in the search's terms."""
    from ..settings import ESTIMATORS, Settings

    name, visibility = ESTIMATORS[method]
    s = Settings(method=name, visibility=visibility)
    current = {"thickness": s.thickness, "split": (s.slices, s.steps), "lowpass_sigma_deg": s.lowpass_sigma_deg,
               "blur": s.deinterleave}
    return {k: current[k] for k, _ in search_space(method)}


def settings_for(method: str, params: dict):
    """The Settings of `method` with the search's `params`."""
    from ..settings import ESTIMATORS, Settings

    name, visibility = ESTIMATORS[method]
    kw = dict(method=name, visibility=visibility, samples=BUDGET, bands=BANDS, seed=0, deinterleave=params["blur"])
    if "thickness" in params:
        kw["thickness"] = params["thickness"]
    if "split" in params:
        kw["slices"], kw["steps"] = params["split"]
    if "lowpass_sigma_deg" in params:
        kw["lowpass_sigma_deg"] = params["lowpass_sigma_deg"]
    return Settings(**kw)


def _show(params: dict) -> str:
    def one(k, v):
        return f"{k} {v[0]}x{v[1]}" if k == "split" else f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"

    return ", ".join(one(k, v) for k, v in params.items())


def tune(study, job: dict, store, progress: bool, echo=print) -> list[dict]:
    """Search every method of ``job["methods"]`` on the even views of `study` ((spec, scene, cameras)
    per scene), evaluate the tuned and the current defaults on the odd views; writes tune.csv and
    tune.md under the store's folder and returns the table's rows."""
    import numpy as np

    from .cluster import run_cells
    from .validate import render_cell, study_job, truth_cell

    views = {"train": [], "test": []}
    for spec, scene, cams in study:
        for v, cam in enumerate(cams):
            base = study_job(spec, scene, cam, job["device"], job["threads"])
            tkey, tjob = truth_cell(base, job["gt_rays"], store)
            views["train" if v % 2 == 0 else "test"].append((scene.name, v, base, tkey, tjob))
    if not views["test"]:
        from ..errors import InputError

        raise InputError("--tune: every scene needs at least two views (even ones train, odd ones test): --views 2 or more")

    def cells(method, params, split):
        return [render_cell(base, tkey, tjob, settings_for(method, params),
                            dict(scene=name, view=v, method=method, params=_show(params)), 0, store)
                for name, v, base, tkey, tjob in views[split]]

    def score(method, params, split) -> dict:
        rows = store.rows([c.key for c in cells(method, params, split)])
        return {"rgb_rmse": float(np.mean([r["rgb_rmse"] for r in rows])),
                "ao_rmse": float(np.mean([r["ao_rmse"] for r in rows])),
                "ao_psnr": float(-10 * np.log10(np.mean([10 ** (-r["ao_psnr"] / 10) for r in rows])))}

    methods = job["methods"]
    best = {m: defaults(m) for m in methods}
    steps = max(len(search_space(m)) for m in methods)
    for i in range(steps):
        tried = {}
        for m in methods:
            if i < len(search_space(m)):
                name, values = search_space(m)[i]
                # the current value first: a tie keeps it
                tried[m] = [best[m]] + [dict(best[m], **{name: x}) for x in values if x != best[m][name]]
        run_cells([c for m, ps in tried.items() for p in ps for c in cells(m, p, "train")], store, job["client"],
                  progress, desc=f"tune {i + 1}/{steps}")
        for m, ps in tried.items():
            best[m] = min(ps, key=lambda p: score(m, p, "train")[objective(m)])
    final = [c for m in methods for p in (defaults(m), best[m]) for c in cells(m, p, "test")]
    run_cells(final, store, job["client"], progress, desc="tune: held-out views")
    table = []
    for m in methods:
        o = objective(m)
        d_train, t_train = score(m, defaults(m), "train"), score(m, best[m], "train")
        d_test, t_test = score(m, defaults(m), "test"), score(m, best[m], "test")
        table.append(dict(method=m, objective=o, defaults=_show(defaults(m)), tuned=_show(best[m]),
                          train_default=d_train[o], train_tuned=t_train[o], test_default=d_test[o], test_tuned=t_test[o],
                          gap=t_test[o] - t_train[o], gap_default=d_test[o] - d_train[o],
                          test_ao_psnr_default=d_test["ao_psnr"], test_ao_psnr_tuned=t_test["ao_psnr"],
                          held_out_no_worse=bool(t_test[o] <= d_test[o])))
        echo(f"  {m}: tuned {table[-1]['tuned']}; held-out {o} {d_test[o]:.5f} (defaults) -> "
             f"{t_test[o]:.5f} (tuned), train/test gap {table[-1]['gap']:+.5f}")
    write_table(store.folder, table, views, job)
    return table


COLUMNS = ["method", "objective", "defaults", "tuned", "train_default", "train_tuned", "test_default", "test_tuned", "gap",
           "gap_default", "test_ao_psnr_default", "test_ao_psnr_tuned", "held_out_no_worse"]


def write_table(out: Path, table: list[dict], views: dict, job: dict) -> None:
    from ..io import atomic_output
    from .validate import _table

    with atomic_output(out / "tune.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            for r in table:
                w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in COLUMNS})
    scenes = sorted({v[0] for v in views["train"]})
    text = "\n".join([
        f"{TUNE_HEADING}\n",
        f"Coordinate search of each method's free parameters (`warp-sshao validate --tune`, {job['width']}x"
        f"{job['height']}, truth {job['gt_rays']} rays per pixel, {BUDGET} samples or depth fetches, {BANDS} bands) on "
        f"{len(views['train'])} training views (the even views of {', '.join(scenes)}), reported on "
        f"{len(views['test'])} held-out views (the odd ones). Errors: mean RMSE of the objective against the truth "
        "(ao for the AO methods, the 3-band shading for the SH methods); gap: held-out minus training error of the "
        "tuned values (`gap_default`: of the defaults; the views differ, so overfitting shows as a gap larger than "
        "the defaults'); AO PSNR of the held-out views.\n",
        _table(table, COLUMNS), ""])
    with atomic_output(out / "tune.md") as tmp:
        Path(tmp).write_text(text)
    # report.md's section: replaced where a study's report is there, else the report's only section
    report = out / "report.md"
    head = report.read_text().split(f"\n{TUNE_HEADING}\n")[0].rstrip("\n") if report.is_file() else "# Validation report"
    with atomic_output(report) as tmp:
        Path(tmp).write_text(f"{head}\n\n{text}")
