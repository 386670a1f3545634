"""``warp-sshao validate``: every screen-space method against the ray-traced truth, with its cost.

For each scene and camera one ground-truth trace (``gt`` at 4 bands: the SH projections of lower band
counts are its leading coefficients) and one ``reference`` trace (lights not band-limited) are made
and reused by every row. Each row is one (scene, method, samples, bands, filter) render; its shaded
image is compared with the truth shaded with the same bands (the screen-space error), and the truth
itself with the reference (the band-limiting error). Writes results.csv, report.md, plots and image
grids, and optionally the README's results section.

Each render and each truth is a task (``plan_cells`` lists them, ``study.cluster`` runs them on Dask,
``study.store`` keeps their rows); a scene may have several views (rows carry ``view``), and the
claims, plots and summaries read the mean over them (``view_means``).
"""
from __future__ import annotations

import csv
import math
from dataclasses import asdict
from pathlib import Path

from ..settings import ESTIMATORS, SLICE_WALKS

FILTERS = {
    "on": dict(deinterleave=True, lowpass_sigma_deg=None),
    "off": dict(deinterleave=False, lowpass_sigma_deg=0.0),
    "blur": dict(deinterleave=True, lowpass_sigma_deg=0.0),
    "lowpass": dict(deinterleave=False, lowpass_sigma_deg=None),
}
# validate's method names are settings.ESTIMATORS: "sshao" is the paper's point estimator there
# whatever sshao's default visibility, so that the paper's claims below compare the paper's estimator
README_BEGIN = "<!-- validate:begin -->"
README_END = "<!-- validate:end -->"


def slice_split(fetches: int, method: str = "sshao_bitmask") -> tuple[int, int]:
    """(slices, steps) of slice walk `method` reading `fetches` depths per pixel (2 sides x slices x
    steps): the method's default slices where they divide the budget (else one), the steps up to 16,
    then more slices; at 16 fetches, the method's defaults. Steps before slices: sshao bitmask, mean AO
    PSNR of five scenes (docs/horizon.md), 32 fetches 1 x 16 32.42 dB, 2 x 8 32.40 (a slice costs
    more than 8 steps); 64 fetches 2 x 16 33.65, 4 x 8 32.47."""
    from ..settings import Settings

    name, visibility = ESTIMATORS[method]
    pairs = fetches // 2
    slices = Settings(method=name, visibility=visibility).slices
    slices = slices if pairs % slices == 0 else 1
    steps = min(pairs // slices, 16)
    return pairs // steps, steps


def check_fetches(values: list[int]) -> None:
    from ..errors import InputError

    for f in values:
        if not (f % 2 == 0 and 2 <= f <= 2048 and (f <= 32 or f % 32 == 0)):
            raise InputError(f"--fetches: expected even depth-fetch counts in [2, 32] or multiples of 32 up to "
                             f"2048 (2 sides x slices x steps), got {f}")


def trace_truth(scene, cam, gt_rays: int, device, progress: bool, dscene=None) -> dict:
    """One gt (4 bands) and one reference trace for this scene and camera, reused by every row."""
    import numpy as np

    from ..render.pipeline import camera_light_sh, render
    from ..render.raster import upload
    from ..settings import Settings

    ds = dscene if dscene is not None else upload(scene, 0.0, device=device)
    s = Settings(method="gt", bands=4, gt_rays=gt_rays)
    gt = render(scene, s, cam, device=device, dscene=ds, progress=progress)
    ref = render(scene, s.with_(method="reference"), cam, device=device, dscene=ds, progress=progress)
    g = gt.gbuffer.numpy()
    sht = gt.occlusion.shT.numpy().astype(np.float64)
    light4 = camera_light_sh(scene.lighting, cam, 4)
    gt_rgb = {}
    for b in (1, 2, 3, 4):
        nb = b * b
        e = np.maximum(sht[..., :nb] @ light4[:nb], 0.0)  # albedo * shT . L with b bands
        gt_rgb[b] = (g["albedo"] * e).astype(np.float32)
    return {"dscene": ds, "mask": g["coverage"] > 0, "ao": gt.occlusion.ao.numpy(), "sht": sht,
            "gt_rgb": gt_rgb, "ref_rgb": ref.rgb.numpy(), "radius": gt.radius}


def evaluate_row(scene, cam, settings, truth, device, repeat: int):
    """Errors of one render with its SH buffers against the truth, and the stage times of the frame
    bench times (``study.bench.frame_stage_medians``: the same images, without the SH buffers; not
    timed, NaN, for `repeat` 0)."""
    from ..render.pipeline import render
    from .bench import frame_stage_medians
    from .metrics import compare

    res = render(scene, settings, cam, device=device, dscene=truth["dscene"])
    nan = float("nan")
    times = (frame_stage_medians(scene, settings, cam, device, truth["dscene"], repeat) if repeat else
             dict(sample=nan, filter=nan, shade=nan, frame=nan))
    occ = res.occlusion
    sht = occ.shT.numpy() if occ.shT is not None else None
    m = compare(occ.ao.numpy(), truth["ao"], res.rgb.numpy(), truth["gt_rgb"][settings.bands], truth["mask"],
                sht, truth["sht"], settings.bands)
    ref = compare(occ.ao.numpy(), truth["ao"], res.rgb.numpy(), truth["ref_rgb"], truth["mask"])
    m["ref_rgb_rmse"] = ref["rgb_rmse"]
    for stage in ("sample", "filter", "shade", "frame"):
        m[f"{stage}_ms"] = times[stage] * 1e3
    return m, res


def band_limit_row(truth, bands: int) -> dict:
    from .metrics import image_metrics

    m = image_metrics(truth["gt_rgb"][bands], truth["ref_rgb"], truth["mask"])
    return {"ao_rmse": 0.0, "ao_psnr": float("inf"), "sht_rel_l2": 0.0, "rgb_rmse": m["rgb_rmse"],
            "rgb_psnr": m["rgb_psnr"], "ssim": m["ssim"], "flip": m["flip"], "ref_rgb_rmse": m["rgb_rmse"],
            "sample_ms": float("nan"), "filter_ms": float("nan"), "shade_ms": float("nan"), "frame_ms": float("nan")}


def study_job(spec: str, scene, cam, device: str, threads: int) -> dict:
    """What every task of one scene and camera needs to find them on a worker."""
    from .store import code_version, scene_hash

    return dict(spec=spec, scene_hash=scene_hash(scene), camera=cam.to_json_dict(), device=device, threads=threads,
                code=code_version())


def truth_cell(base: dict, gt_rays: int, store) -> tuple[str, dict]:
    """The key and task job of the truth of the scene and camera of `base` (``study_job``)."""
    from ..scene.camera import camera_from_dict
    from .store import truth_key

    key = truth_key(base["scene_hash"], camera_from_dict(base["camera"], "camera"), gt_rays, base["device"])
    return key, dict(base, gt_rays=gt_rays, path=str(store.truth_path(key)))


def render_cell(base: dict, tkey: str, tjob: dict, settings, meta: dict, repeat: int, store, image: bool = False):
    """The cell of one render with `settings` against the truth `tkey`; `meta` names it in its row."""
    from .cluster import Cell
    from .store import cell_key

    key = cell_key(tkey, meta["method"], settings, repeat)
    job = dict(base, settings=asdict(settings), meta=meta, repeat=repeat,
               image=str(store.image_path(key)) if image else None)
    return Cell(key, tkey, tjob, job)


def plan_cells(views: list[tuple[str, object, list]], methods, samples, fetches, bands, filters, distances, ranges,
               gt_rays: int, repeat: int, device: str, threads: int, store) -> tuple[list, dict]:
    """The study's cells in row order: for each scene (`views`: (spec, scene, cameras)) and camera, every
    (method, budget, bands, filter, distances, range check) render and the ``gt<L>`` rows; and per
    scene the keys of its image grid (the first camera's truth, and per method its cell at 16 samples
    or fetches, 3 bands, filters on)."""
    from ..settings import Settings
    from .cluster import Cell
    from .store import cell_key

    default_d = Settings().distances
    cells, grids = [], {}
    for spec, scene, cameras in views:
        for v, cam in enumerate(cameras):
            base = study_job(spec, scene, cam, device, threads)
            tkey, tjob = truth_cell(base, gt_rays, store)
            if v == 0:
                grids[scene.name] = (tkey, {})
            # blur == on and lowpass == off for the methods without SH vectors: those rows would repeat
            # (n: samples of a point method, depth fetches of a slice walk)
            combos = [(m, n, b, f, d, r) for m in methods for n in (fetches if m in SLICE_WALKS else samples)
                      for b in bands for f in filters for d in distances for r in ranges
                      if m.startswith("sshao") or f in ("on", "off")]
            seen = set()
            for m, n, b, f, d, r in combos:
                method, visibility = ESTIMATORS[m]
                walk = dict(zip(("slices", "steps"), slice_split(n, m))) if m in SLICE_WALKS else {}
                settings = Settings(method=method, visibility=visibility, samples=16 if walk else n, bands=b, distances=d,
                                    range_check=r, seed=0, **walk, **{k: x for k, x in FILTERS[f].items() if x is not None})
                if settings in seen:  # a filter that is another for this method (low-pass off by default: blur is on)
                    continue
                seen.add(settings)
                meta = dict(scene=scene.name, view=v, method=m, samples="-" if walk else n, bands=b, filter=f,
                            distances=d, range_check=r, visibility=visibility, slices=walk.get("slices", "-"),
                            steps=walk.get("steps", "-"), fetches=n)
                grid = v == 0 and n == 16 and b == 3 and f == "on" and r and d == default_d
                cell = render_cell(base, tkey, tjob, settings, meta, repeat, store, image=grid)
                cells.append(cell)
                if grid:
                    grids[scene.name][1][m] = cell.key
            for b in bands:  # the band-limiting error itself: gt shaded with b bands vs the reference
                meta = dict(scene=scene.name, view=v, method=f"gt{b}", samples=gt_rays, bands=b, filter="-",
                            distances="-", range_check="-", visibility="-", slices="-", steps="-", fetches="-")
                key = cell_key(tkey, f"gt{b}", None, 0)
                cells.append(Cell(key, tkey, tjob, dict(base, settings=None, bands=b, meta=meta)))
    return cells, grids


METRICS = ("ao_rmse", "ao_psnr", "sht_rel_l2", "rgb_rmse", "rgb_psnr", "ssim", "flip", "ref_rgb_rmse", "sample_ms",
           "filter_ms", "shade_ms", "frame_ms")


def view_means(rows: list[dict]) -> list[dict]:
    """One row per (scene, method, budget, bands, filter, ...) with each error and time the mean over
    its views (PSNRs as the PSNR of the mean squared error), view "mean"; the rows themselves where
    every scene has one view. The claims, plots and summaries read these."""
    import numpy as np

    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple((k, r[k]) for k in COLUMNS if k not in METRICS and k != "view"), []).append(r)
    if all(len(g) == 1 for g in groups.values()):
        return rows
    out = []
    for ident, group in groups.items():
        m = dict(ident, view="mean")
        for k in METRICS:
            v = np.array([g[k] for g in group], float)
            if k.endswith("_psnr"):  # the mean of the squared errors, as the PSNR of all views' pixels
                m[k] = float(-10.0 * np.log10(np.mean(10.0 ** (-v / 10.0)))) if np.all(np.isfinite(v)) else float(np.mean(v))
            else:
                m[k] = float(np.mean(v))
        out.append(m)
    return out


COLUMNS = ["scene", "view", "method", "samples", "bands", "filter", "distances", "range_check", "visibility", "slices",
           "steps", "fetches", "ao_rmse", "ao_psnr",
           "sht_rel_l2", "rgb_rmse", "rgb_psnr", "ssim", "flip", "ref_rgb_rmse", "sample_ms", "filter_ms",
           "shade_ms", "frame_ms"]


def write_csv(path: Path, rows: list[dict]) -> None:
    from ..io import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in COLUMNS})


def _find(rows, **kw):
    return [r for r in rows if all(r.get(k) == v for k, v in kw.items())]


def evaluate_claims(rows: list[dict]) -> list[dict]:
    """The seed's claims as measured rows (each with the figures that decide it)."""
    import numpy as np

    from ..settings import Settings
    from .bench import COST_RATIO_TARGET

    d = Settings().distances
    base = dict(filter="on", distances=d, range_check=True)
    claims = []
    cost = []
    for r in _find(rows, method="sshao", **base):
        a = _find(rows, method="ssao", scene=r["scene"], samples=r["samples"], bands=r["bands"], **base)
        if a:
            cost.append(r["sample_ms"] / a[0]["sample_ms"])
    if cost:
        claims.append({"claim": f"SSSHO's sampling cost within {COST_RATIO_TARGET}x of SSAO's at equal samples "
                                f"(the frame bench times)",
                       "measured": f"median ratio {np.median(cost):.2f} (max {np.max(cost):.2f}) over {len(cost)} rows",
                       "holds": bool(np.median(cost) <= COST_RATIO_TARGET)})
    pairs = []
    for r in _find(rows, method="sshao", scene="figure1", bands=3, **base):
        a = _find(rows, method="ssao", scene="figure1", samples=r["samples"], bands=3, **base)
        if a:
            pairs.append((r["samples"], r["rgb_rmse"], a[0]["rgb_rmse"]))
    if pairs:
        claims.append({"claim": "SSSHO's shaded error below SSAO+SH lighting's on figure1 (3 bands)",
                       "measured": "; ".join(f"N={n}: {x:.4f} vs {y:.4f}" for n, x, y in pairs),
                       "holds": all(x < y for _, x, y in pairs)})
    for with_, without, what in (("lowpass", "off", "alone lowers the shaded error of noisy (unblurred)"),
                                 ("on", "blur", "after the blur lowers the shaded error of")):
        low = []
        for r in _find(rows, method="sshao", samples=4, filter=with_, distances=d, range_check=True):
            o = _find(rows, method="sshao", samples=4, filter=without, scene=r["scene"], bands=r["bands"],
                      distances=d, range_check=True)
            if o and r["bands"] > 1:
                low.append((r["scene"], r["bands"], r["rgb_rmse"], o[0]["rgb_rmse"]))
        if low:
            claims.append({"claim": f"the SH low-pass {what} 4-sample renders",
                           "measured": "; ".join(f"{s} L={b}: {x:.4f} vs {y:.4f} without" for s, b, x, y in low),
                           "holds": all(x < y for *_, x, y in low)})
    filt = []
    for r in _find(rows, method="sshao", samples=4, filter="on", distances=d, range_check=True):
        o = _find(rows, method="sshao", samples=4, filter="off", scene=r["scene"], bands=r["bands"], distances=d,
                  range_check=True)
        if o:
            filt.append((r["scene"], r["bands"], r["rgb_rmse"], o[0]["rgb_rmse"]))
    if filt:
        claims.append({"claim": "both filters (blur + SH low-pass) lower the shaded error of 4-sample renders",
                       "measured": "; ".join(f"{s} L={b}: {x:.4f} vs {y:.4f} unfiltered" for s, b, x, y in filt),
                       "holds": all(x < y for *_, x, y in filt)})
    one = []
    for r in _find(rows, method="sshao", bands=1, **base):
        a = _find(rows, method="ssao", scene=r["scene"], samples=r["samples"], bands=1, **base)
        if a:
            one.append(abs(r["ao_rmse"] - a[0]["ao_rmse"]) + abs(r["rgb_rmse"] - a[0]["rgb_rmse"]))
    if one:
        claims.append({"claim": "with one band SSSHO equals AO (SSAO's ao and shading)",
                       "measured": f"max |difference| of ao RMSE + image RMSE {max(one):.2e} over {len(one)} rows",
                       "holds": bool(max(one) < 1e-4)})
    return claims + horizon_claims(rows)


def horizon_claims(rows: list[dict]) -> list[dict]:
    """The slice-walk estimators' targets (docs/horizon.md), from the rows at each one's default slices x
    steps (3 bands, filters on) beside SSAO's 16 samples."""
    import numpy as np

    from ..settings import Settings

    s = Settings()
    at = dict(bands=3, filter="on", distances=s.distances, range_check=True)

    def default(m):
        d = Settings(method=ESTIMATORS[m][0], visibility=ESTIMATORS[m][1])
        return dict(slices=d.slices, steps=d.steps, **at)

    claims = []
    for m, each, mean in (("sshao_bitmask", 29.0, 33.0), ("gtao", 26.0, None)):
        sel = _find(rows, method=m, **default(m))
        if sel:
            v = [r["ao_psnr"] for r in sel]
            claims.append({"claim": f"{m} at its defaults ({default(m)['slices']} x {default(m)['steps']}): AO PSNR "
                                    f">= {each:g} dB on every "
                                    "scene"
                           + (f" and >= {mean:g} dB on average" if mean else ""),
                           "measured": "; ".join(f"{r['scene']} {r['ao_psnr']:.2f}" for r in sel)
                           + f"; mean {np.mean(v):.2f}",
                           "holds": bool(min(v) >= each and (mean is None or np.mean(v) >= mean))})
    b = _find(rows, method="sshao_bitmask", scene="figure1", **default("sshao_bitmask"))
    a = _find(rows, method="ssao", scene="figure1", samples=16, **at)
    if a and b:
        ratio = b[0]["rgb_rmse"] / a[0]["rgb_rmse"]
        claims.append({"claim": "figure1: sshao_bitmask's shaded RMSE <= 0.7x ssao's (16 samples)",
                       "measured": f"{b[0]['rgb_rmse']:.4f} vs {a[0]['rgb_rmse']:.4f} ({ratio:.3f}x)",
                       "holds": bool(ratio <= 0.7)})
    eq = []
    for a in _find(rows, method="ssao", samples=16, **at):
        cheap = [r for r in _find(rows, method="sshao_bitmask", scene=a["scene"], **at)
                 if r["sample_ms"] <= a["sample_ms"]]
        if cheap:
            best = max(cheap, key=lambda r: r["ao_psnr"])
            eq.append((a["scene"], best["ao_psnr"] - a["ao_psnr"], best["fetches"]))
        else:
            eq.append((a["scene"], float("nan"), "-"))
    if eq:
        claims.append({"claim": "equal time: the best sshao_bitmask row whose sampling time is at most ssao-16's is "
                                ">= 3 dB AO PSNR above it on every scene",
                       "measured": "; ".join(f"{sc} {d:+.2f} dB ({f} fetches)" if f != "-" else
                                             f"{sc}: no sshao_bitmask budget as fast as ssao-16" for sc, d, f in eq),
                       "holds": all(d >= 3.0 for _, d, _ in eq)})
    return claims


def make_plots(rows: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure
    from ..settings import Settings

    d = Settings().distances
    names = []
    for scene in sorted({r["scene"] for r in rows}):
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for m, style in (("ssao", "o-"), ("ssdo", "s-"), ("sshao", "^-")):
            for f, alpha in (("on", 1.0), ("off", 0.4)):
                sel = sorted(_find(rows, scene=scene, method=m, bands=3, filter=f, distances=d, range_check=True),
                             key=lambda r: r["samples"])
                if sel:
                    ax[0].plot([r["sample_ms"] + r["filter_ms"] for r in sel], [r["rgb_rmse"] for r in sel], style,
                               alpha=alpha, label=f"{m} filter {f}")
                    ax[1].plot([r["samples"] for r in sel], [r["ao_rmse"] for r in sel], style, alpha=alpha,
                               label=f"{m} filter {f}")
        ax[0].set_xlabel("sample + filter time (ms)")
        ax[0].set_ylabel("shaded RMSE vs truth (3 bands)")
        ax[1].set_xlabel("samples per pixel")
        ax[1].set_ylabel("ao RMSE vs truth")
        ax[1].set_xscale("log", base=2)
        for a in ax:
            a.grid(alpha=0.3)
        if ax[0].lines:  # rows with 3 bands only
            ax[0].legend(fontsize=7)
        fig.suptitle(f"{scene}: error versus cost")
        fig.tight_layout()
        name = f"error_cost_{scene}.png"
        save_figure(fig, out / name)
        names.append(name)
    return names


def make_pareto_plots(rows: list[dict], out: Path, threads: int) -> list[str]:
    """Per scene, AO PSNR and shaded RMSE against the sampling kernel's time, every estimator through
    its sample counts or depth-fetch budgets (3 bands, filters on), with the Pareto front (no other
    row both faster and better) drawn through."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure
    from ..settings import Settings

    at = dict(bands=3, filter="on", distances=Settings().distances, range_check=True)
    names = []
    for scene in sorted({r["scene"] for r in rows if r["method"] in ESTIMATORS}):
        sel = [r for r in _find(rows, scene=scene, **at) if r["method"] in ESTIMATORS]
        if not sel:
            continue
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        for k, (key, better) in enumerate((("ao_psnr", max), ("rgb_rmse", min))):
            for m in ESTIMATORS:
                line = sorted((r for r in sel if r["method"] == m), key=lambda r: r["fetches"])
                if line:
                    ax[k].plot([r["sample_ms"] for r in line], [r[key] for r in line], "o-", ms=4, label=m)
                    for r in line:
                        ax[k].annotate(str(r["fetches"]), (r["sample_ms"], r[key]), fontsize=6,
                                       textcoords="offset points", xytext=(3, 2))
            front, best = [], None
            for r in sorted(sel, key=lambda r: r["sample_ms"]):
                if best is None or better(r[key], best) != best:
                    front.append(r)
                    best = r[key]
            ax[k].step([r["sample_ms"] for r in front], [r[key] for r in front], "k--", where="post", lw=0.8,
                       label="Pareto front")
            ax[k].set_xscale("log")
            ax[k].set_xlabel(f"sampling kernel (ms, {threads} threads)")
            ax[k].grid(alpha=0.3)
        ax[0].set_ylabel("AO PSNR vs truth (dB)")
        ax[1].set_ylabel("shaded RMSE vs truth (3 bands)")
        ax[0].legend(fontsize=7)
        fig.suptitle(f"{scene}: error versus time (labels: depth fetches per pixel)")
        fig.tight_layout()
        name = f"pareto_{scene}.png"
        save_figure(fig, out / name)
        names.append(name)
    return names


def write_grid(path: Path, grid: dict, truth: dict) -> str:
    import numpy as np

    from ..io import label_image, to_display, write_png

    ref = truth["gt_rgb"][3]
    panels, errs = [], []
    scale = float(np.percentile(ref[truth["mask"]], 99)) if truth["mask"].any() else 1.0
    for name, img in grid.items():
        panels.append(label_image(to_display(img), name))
        err = np.abs(img - ref).sum(axis=-1) / max(3 * 0.1 * scale, 1e-9)
        heat = np.stack([np.clip(err, 0, 1), np.clip(err - 1, 0, 1) * 0.5, np.zeros_like(err)], -1)
        errs.append(label_image((heat * 255).astype(np.uint8), f"|{name} - gt|"))
    h, w = panels[0].shape[:2]
    gap = np.full((h, 3, 3), 255, np.uint8)
    top = np.concatenate(sum(([p, gap] for p in panels), [])[:-1], axis=1)
    bottom = np.concatenate(sum(([p, gap] for p in errs), [])[:-1], axis=1)
    write_png(path, np.concatenate([top, np.full((3, top.shape[1], 3), 255, np.uint8), bottom], axis=0))
    return path.name


def _table(rows: list[dict], cols: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return "inf" if math.isinf(v) else "-" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]).replace("|", "\\|") for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def summary_rows(rows: list[dict]) -> list[dict]:
    from ..settings import Settings

    d = Settings().distances
    return [r for r in rows if r["method"] not in ESTIMATORS or  # the truth's rows, gt<bands>
            (r["bands"] == 3 and r["distances"] == d and r["range_check"] is True and r["filter"] in ("on", "off")
             and (r["fetches"] == 16 if r["method"] in SLICE_WALKS else r["samples"] in (4, 16)))]


def make_report(rows, claims, plots, images, width, height, gt_rays, device, summary=None) -> str:
    """report.md: the claims, the summary and plots (from `summary`, default the rows: ``view_means``),
    the image grids and every row."""
    views = len({(r["scene"], r["view"]) for r in rows}) if rows and "view" in rows[0] else 0
    parts = [f"# Validation report\n\n{width}x{height}, truth: {gt_rays} stratified rays per pixel, device {device}, "
             f"{views} scene views. "
             "Shaded errors compare with the truth shaded with the same bands; `ref_rgb_rmse` with the reference "
             "(not band-limited); rows `gtL` give the band-limiting error alone. Claims, summary and plots: "
             "the mean over each scene's views.\n",
             "## Claims\n", _table(claims, ["claim", "measured", "holds"]), "\n## Summary (3 bands)\n",
             _table(summary_rows(rows if summary is None else summary), COLUMNS), "\n## Plots\n"]
    parts += [f"![{p}]({p})\n" for p in plots]
    parts.append("\n## Images (16 samples or depth fetches, 3 bands, filters on; bottom row: error against the "
                 "truth)\n")
    parts += [f"![{p}]({p})\n" for p in images.values()]
    parts += ["\n## All rows\n", _table(rows, COLUMNS), "\n"]
    return "\n".join(parts)


def summary_markdown(rows, claims, width, height, gt_rays, out: Path) -> str:
    """The README's section: the claims, and each estimator at the default budget (16 samples or 16
    depth fetches, filters on) with the band-limiting error of the 3-band truth."""
    cols = ["scene", "method", "samples", "fetches", "ao_psnr", "ao_rmse", "rgb_rmse", "ssim", "flip", "sample_ms"]
    budget = [r for r in summary_rows(rows) if r["method"] == "gt3" or
              (r["filter"] == "on" and 16 in (r["samples"], r["fetches"]))]
    return "\n".join([
        f"Produced by `warp-sshao validate {' '.join(sorted({r['scene'] for r in rows}))} --out {out} --readme README.md` "
        f"({width}x{height}, truth {gt_rays} rays per pixel, 3 bands; every row in `{out}/report.md`).\n",
        _table([{**c, "measured": _clip(c["measured"])} for c in claims], ["claim", "measured", "holds"]), "",
        _table(budget, cols)])


def indirect_study(scenes_cams, estimators: list[str], gt_rays: int, device, progress: bool, out: Path):
    """``validate --indirect``: the error split of each screen-space bounce among `estimators`
    (``study.indirect``) on every (scene, camera); writes indirect.csv, returns report.md's section
    and the claim."""
    from ..settings import INDIRECT_METHODS, RAY_TRACED, Settings
    from .indirect import TARGET_RATIO, report_section, study_scene, write_csv

    methods = {m: Settings(method=ESTIMATORS[m][0], visibility=ESTIMATORS[m][1], indirect="on", seed=0)
               for m in estimators if ESTIMATORS[m][0] in INDIRECT_METHODS and ESTIMATORS[m][0] not in RAY_TRACED}
    rows = [r for scene, cam in scenes_cams for r in study_scene(scene, cam, methods, gt_rays, device, progress)]
    write_csv(out / "indirect.csv", rows)
    worst = max(rows, key=lambda r: r["ratio"] if not math.isnan(r["ratio"]) else math.inf)
    claim = {"claim": f"each screen-space bounce's indirect RMSE <= {TARGET_RATIO}x leaving it out (on-screen truth)",
             "measured": f"worst {worst['method']} on {worst['scene']}: ratio {worst['ratio']:.3f}; "
                         f"{sum(r['holds'] for r in rows)} of {len(rows)} hold",
             "holds": all(r["holds"] for r in rows)}
    return report_section(rows, gt_rays), claim


def _clip(text: str, limit: int = 110) -> str:
    """A claim's measurement shortened for the README (report.md keeps it whole)."""
    return text if len(text) <= limit else text[:limit].rsplit(";", 1)[0] + "; ..."


def check_readme(path, begin: str = README_BEGIN, end: str = README_END) -> Path:
    """Validate a --readme target before any work: a readable file with both markers, in a folder
    where it can be rewritten."""
    from ..errors import InputError
    from ..io import check_output_path, require_file

    p = require_file(path, f"--readme '{path}'")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"--readme '{p}': unreadable ({e.__class__.__name__}: {e})") from None
    if begin not in text or end not in text:
        raise InputError(f"--readme '{p}': markers {begin} ... {end} not found")
    return check_output_path(p, (p.suffix.lower(),))


def update_readme(path: Path, body: str, begin: str = README_BEGIN, end: str = README_END) -> None:
    """Replace the text between the `begin` and `end` markers of `path` with `body`."""
    from ..errors import InputError
    from ..io import atomic_output

    text = path.read_text() if path.exists() else ""
    if begin not in text or end not in text:
        raise InputError(f"--readme '{path}': markers {begin} ... {end} not found")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    with atomic_output(path) as tmp:
        Path(tmp).write_text(f"{head}{begin}\n{body}\n{end}{tail}")
