"""The error split of a screen-space bounce (``validate --indirect``; docs/method.md, "Indirect light").

For one scene and camera two ray-traced truths are traced (``gt`` at the estimators' bands, so that
the senders are lit by the same SH lighting as a screen-space first pass): the full one-bounce truth
(``indirect="on"``) and the on-screen truth (``indirect="onscreen"``: only senders the G-buffer
shows). Each screen-space method with ``indirect="on"`` is then scored on its ``indirect`` image,
over the covered pixels, RMSE of R,G,B:

    est_rmse     against the on-screen truth: the estimator's own error
    omit_rmse    the on-screen truth against 0: the error of leaving the bounce out
    ratio        est_rmse / omit_rmse (target <= 0.5: the bounce removes at least half that error)
    unseen_rmse  the on-screen truth against the full truth: what the screen cannot see
    full_rmse    against the full truth (both errors together)

The truths carry Monte Carlo noise: ``truth_noise`` is the RMSE between the on-screen truth and a
second trace with another seed, divided by sqrt 2 (the noise of one trace), the floor under est_rmse.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

COLUMNS = ["scene", "method", "est_rmse", "omit_rmse", "ratio", "holds", "unseen_rmse", "full_rmse", "truth_noise",
           "indirect_share", "onscreen_share"]
TARGET_RATIO = 0.5


def trace_truths(scene, cam, settings, device, progress: bool = False) -> dict:
    """The full and on-screen one-bounce truths (``gt``, the bands and radius of `settings`) and a
    second on-screen trace with another seed (its noise), as numpy arrays, with the coverage mask."""
    from ..render.pipeline import render
    from ..render.raster import upload_scene

    ds = upload_scene(*scene.flatten(), device=device)
    s = settings.with_(method="gt", indirect="on")
    full = render(scene, s, cam, device=device, dscene=ds, progress=progress, want_sh=False)
    ons = render(scene, s.with_(indirect="onscreen"), cam, device=device, dscene=ds, progress=progress, want_sh=False)
    again = render(scene, s.with_(indirect="onscreen", seed=s.seed + 1), cam, device=device, dscene=ds,
                   progress=progress, want_sh=False)
    return {"dscene": ds, "mask": full.gbuffer.prim_index.numpy() >= 0, "full": full.indirect.numpy(),
            "onscreen": ons.indirect.numpy(), "onscreen_again": again.indirect.numpy(), "direct": full.direct.numpy()}


def score(indirect, truth: dict) -> dict:
    """The error split of one method's indirect image (H, W, 3) against the truths."""
    import numpy as np

    from .metrics import rmse

    m = truth["mask"]
    ons, full = truth["onscreen"], truth["full"]
    est = rmse(indirect, ons, m)
    omit = rmse(ons, np.zeros_like(ons), m)
    total = float(np.mean((truth["direct"] + full)[m])) if m.any() else 0.0
    return {"est_rmse": est, "omit_rmse": omit, "ratio": est / omit if omit > 0 else math.nan,
            "holds": bool(omit > 0 and est <= TARGET_RATIO * omit), "unseen_rmse": rmse(ons, full, m),
            "full_rmse": rmse(indirect, full, m),
            "truth_noise": rmse(ons, truth["onscreen_again"], m) / math.sqrt(2.0),
            "indirect_share": float(np.mean(full[m])) / total if total > 0 else 0.0,
            "onscreen_share": float(np.mean(ons[m])) / total if total > 0 else 0.0}


def study_scene(scene, cam, methods: dict, gt_rays: int, device, progress: bool = False) -> list[dict]:
    """Rows of the error split for `methods` ({name: Settings}, each with indirect on and the same
    bands) on one scene and camera."""
    from ..render.pipeline import render

    first = next(iter(methods.values()))
    truth = trace_truths(scene, cam, first.with_(gt_rays=gt_rays, seed=0), device, progress)
    rows = []
    for name, s in methods.items():
        res = render(scene, s, cam, device=device, dscene=truth["dscene"], want_sh=False)
        if res.indirect is None:
            raise ValueError(f"method {name!r} rendered no indirect image (settings.indirect {s.indirect!r})")
        rows.append({"scene": scene.name, "method": name, **score(res.indirect.numpy(), truth)})
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    from ..io import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)


def report_section(rows: list[dict], gt_rays: int) -> str:
    """report.md's section: the table and how many (scene, method) pairs meet the target."""
    def fmt(v):
        return ("yes" if v else "no") if isinstance(v, bool) else f"{v:.4g}" if isinstance(v, float) else str(v)

    held = sum(r["holds"] for r in rows)
    lines = ["## Indirect light (one bounce)\n",
             f"Each screen-space bounce at its defaults with `--indirect`, against the ray-traced one-bounce truth "
             f"(`gt`, {gt_rays} rays per pixel): `est_rmse` against the on-screen truth (senders the G-buffer shows; the "
             f"estimator's error), `omit_rmse` the on-screen truth's bounce against none, `ratio` = est / omit (target "
             f"<= {TARGET_RATIO}), `unseen_rmse` the on-screen truth against the full truth (what the screen cannot "
             f"see), `truth_noise` the truth's own Monte Carlo noise (part of est_rmse), `*_share` the bounce's mean "
             f"over the mean total. RMSE of linear R,G,B over covered pixels. `sshao` is the paper's point estimator; "
             f"`sshao --indirect` at its defaults is `sshao_bitmask`. Target met in {held} of {len(rows)}.\n",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines) + "\n"
