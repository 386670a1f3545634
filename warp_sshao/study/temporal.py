"""``warp-sshao validate --temporal``: temporal accumulation (``render.temporal``) against a ray-traced
truth traced for every frame.

Budget: what a frame of history adds, new directions. For the point estimators (ssao, sshao
--visibility points) that is the samples N; for the slice walks (gtao, vbao, sshao horizon and
bitmask) the slices, whose steps stay as set (``scaled``). "4x the budget" is 4N samples or 4x the
slices.

Orbit: `frames` frames of the camera circling the scene's target (frame k turned by 2 pi k / frames,
meshes at time k / fps), as ``render --orbit``. Each frame gets its own truth (``gt``). Runs: the
budget with a history of 1, 4, 16 and 64 frames, and single frames (no history, the fixed pattern)
at 1x, 4x and 16x the budget. Per frame and run: ao RMSE over the covered pixels, the same inside the
recently-moved mask, and the "noise", the ao RMSE against the single frame at 16x the budget (what
accumulation can remove; the screen-space estimator's own error against the truth it cannot).

Recently-moved mask (ghosting): the pixels of frame k whose surface point, carried back by the
motion vectors into each of the last ``GHOST_FRAMES`` frames, landed on a pixel that an animated
mesh covered there (the trail a moving object leaves), plus those an animated mesh covers now.

Still: the camera and the scene held at frame 0 for ``STILL_FRAMES`` frames with the longest
history, against single frames with the budget x frames (error versus budget per frame x frames).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import warp as wp

from ..settings import budget_text, walks_slices

HISTORIES = (1, 4, 16, 64)
GHOST_FRAMES = 3
STILL_FRAMES = 64
SUMMARY_FROM = 8  # the orbit's figures are means over frames SUMMARY_FROM.. (the histories filled)


def scaled(s, k: int):
    """`s` with k times its per-frame budget: k x the slices of a slice walk (at most 64), else k x the samples."""
    return s.with_(slices=min(s.slices * k, 64)) if walks_slices(s) else s.with_(samples=min(s.samples * k, 4096))


def budget_ratio(s, base) -> float:
    """The budget of `s` as a multiple of `base`'s (``scaled`` caps it)."""
    return s.slices / base.slices if walks_slices(s) else s.samples / base.samples


@wp.kernel
def mark_moved(row0: int, motion: wp.array2d(dtype=wp.vec2), prev_position: wp.array2d(dtype=wp.vec3),
               prev_prim: wp.array2d(dtype=wp.int32), moving: wp.array(dtype=wp.int32),
               out_mask: wp.array2d(dtype=wp.int32)):
    # out_mask |= the pixel's point fell, in that earlier frame, on a pixel an animated mesh covered
    r, col = wp.tid()
    row = row0 + r
    if prev_position[row, col][2] >= 0.0:
        return
    m = motion[row, col]
    i = int(wp.floor(float(col) + 0.5 + m[0]))
    j = int(wp.floor(float(row) + 0.5 + m[1]))
    if i >= 0 and j >= 0 and i < prev_prim.shape[1] and j < prev_prim.shape[0]:
        tri = prev_prim[j, i]
        if tri >= 0:
            if moving[tri] != 0:
                out_mask[row, col] = 1


def _rmse(a, b, mask) -> float:
    import numpy as np

    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[mask]
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")


def moved_masks(scene, poses, prims, device) -> list:
    """Per frame the recently-moved mask (bool numpy (H, W)) from the frames' G-buffers `prims`
    ((g, prim_index) pairs) at `poses` [(t, camera)]."""
    import numpy as np

    from ..render.temporal import motion_vectors
    from ..runtime import buffers
    from ..runtime.parallel import ensure_loaded, launch_rows

    groups = scene.face_groups()
    moving_mesh = np.array([m.animation is not None for m in scene.meshes], np.int32)
    moving_np = moving_mesh[groups] if len(groups) else np.zeros(0, np.int32)
    moving = wp.array(moving_np if len(moving_np) else np.zeros(1, np.int32), dtype=wp.int32, device=device)
    ensure_loaded(__name__, device)
    masks = []
    for k, ((t, cam), (g, prim)) in enumerate(zip(poses, prims)):
        mask = buffers.empty(g.shape, wp.int32, device)
        mask.zero_()
        for back in range(1, min(GHOST_FRAMES, k) + 1):
            tp, cp = poses[k - back]
            motion_vectors(g, scene, t, cam, tp, cp)
            launch_rows(mark_moved, g.shape, [g.motion, g.prev_position, prims[k - back][1], moving, mask], device)
        p = prim.numpy()
        now = (p >= 0) & (moving_np[np.maximum(p, 0)] != 0) if len(moving_np) else np.zeros(p.shape, bool)
        masks.append((mask.numpy() != 0) | now)
    return masks


def run_study(scene, cam, samples: int, frames: int, fps: float, gt_rays: int, device, progress: bool,
              history_default: int) -> tuple[list[dict], dict]:
    """Rows (one per run and frame) and the summary figures of both experiments."""
    from tqdm import tqdm

    from ..render.pipeline import render
    from ..render.temporal import History
    from ..scene.camera import orbit_camera
    from ..settings import Settings, settings_from_dict

    base = settings_from_dict(scene.settings, f"scene '{scene.source}'") if scene.settings else Settings()
    base = base.with_(samples=samples, seed=0, gt_rays=gt_rays)
    if base.method in ("gbuffer", "gt", "reference"):
        base = base.with_(method="sshao")
    step = 2.0 * math.pi / frames
    poses = [(k / fps, orbit_camera(cam, step * k)) for k in range(frames)]
    truth, prims = [], []
    for t, c in tqdm(poses, desc=f"truth {scene.name}", disable=not progress, leave=False):
        r = render(scene, base.with_(method="gt"), c, device=device, t=t)
        truth.append((r.occlusion.ao.numpy(), r.gbuffer.coverage.numpy() > 0))
        prims.append((r.gbuffer, r.gbuffer.prim_index))
    masks = moved_masks(scene, poses, prims, device)

    runs = {f"single {k}x": (k, None) for k in (1, 4, 16)}
    runs.update({f"temporal H={h}": (1, h) for h in sorted({*HISTORIES, history_default})})
    aos = {}
    for name, (n, h) in tqdm(runs.items(), desc=f"orbit {scene.name}", disable=not progress, leave=False):
        hist = History(h) if h else None
        if hist:
            hist.prime(-1.0 / fps, orbit_camera(cam, -step))
        aos[name] = [render(scene, scaled(base, n), c, device=device, t=t, history=hist).occlusion.ao.numpy()
                     for t, c in poses]
    conv = aos["single 16x"]
    rows = []
    for name, (n, h) in runs.items():
        for k in range(frames):
            gt, cov = truth[k]
            mk = masks[k] & cov
            rows.append({"case": "orbit", "run": name, "history": h or 0, "frame": k,
                         "budget": budget_ratio(scaled(base, n), base),
                         "accumulated": min(k + 1, h) if h else 1, "ao_rmse": _rmse(aos[name][k], gt, cov),
                         "moved_rmse": _rmse(aos[name][k], gt, mk), "moved_pixels": int(mk.sum()),
                         "noise_rmse": _rmse(aos[name][k], conv[k], cov)})

    # still camera, still scene
    still_h = max(HISTORIES)
    r = render(scene, base.with_(method="gt"), cam, device=device, t=0.0)
    gt, cov = r.occlusion.ao.numpy(), r.gbuffer.coverage.numpy() > 0
    hist = History(still_h)
    checkpoints = [2 ** i for i in range(int(math.log2(STILL_FRAMES)) + 1)]
    for f in tqdm(range(1, STILL_FRAMES + 1), desc=f"still {scene.name}", disable=not progress, leave=False):
        ao = render(scene, base, cam, device=device, t=0.0, history=hist).occlusion.ao.numpy()
        if f in checkpoints:
            rows.append({"case": "still", "run": f"temporal H={still_h}", "history": still_h, "frame": f - 1,
                         "budget": 1, "accumulated": f, "ao_rmse": _rmse(ao, gt, cov),
                         "moved_rmse": float("nan"), "moved_pixels": 0, "noise_rmse": float("nan")})
    for f in checkpoints:
        more = scaled(base, f)
        ao = render(scene, more, cam, device=device, t=0.0).occlusion.ao.numpy()
        rows.append({"case": "still", "run": "single", "history": 0, "frame": 0, "budget": budget_ratio(more, base),
                     "accumulated": 1, "ao_rmse": _rmse(ao, gt, cov), "moved_rmse": float("nan"),
                     "moved_pixels": 0, "noise_rmse": float("nan")})
    return rows, {"budget": budget_text(base), "history_default": history_default, "still_history": still_h}


def _orbit_mean(rows, run: str, key: str) -> float:
    import numpy as np

    v = [r[key] for r in rows if r["case"] == "orbit" and r["run"] == run and r["frame"] >= SUMMARY_FROM
         and not math.isnan(r[key])]
    return float(np.mean(v)) if v else float("nan")


def evaluate_claims(rows, info) -> list[dict]:
    """The issue's temporal claims as measured figures."""
    n, hd = info["budget"], info["history_default"]
    tem, one, many = f"temporal H={hd}", "single 1x", "single 4x"
    e_t, e_1, e_4 = (_orbit_mean(rows, r, "ao_rmse") for r in (tem, one, many))
    g_t, g_1 = _orbit_mean(rows, tem, "moved_rmse"), _orbit_mean(rows, one, "moved_rmse")
    still = {r["budget"]: r["ao_rmse"] for r in rows if r["case"] == "still" and r["run"] == "single"}
    last = [r for r in rows if r["case"] == "still" and r["run"].startswith("temporal")]
    last = max(last, key=lambda r: r["accumulated"])
    ref = still.get(16, float("nan"))
    span = f"frames {SUMMARY_FROM}+"
    return [
        {"claim": f"orbit: {n} with --temporal (history {hd}) at most 0.8x the error without it",
         "measured": f"ao RMSE {e_t:.4f} vs {e_1:.4f} ({e_t / e_1:.3f}x), {span}", "holds": bool(e_t <= 0.8 * e_1)},
        {"claim": f"orbit: {n} with --temporal no worse than 4x that budget without it",
         "measured": f"ao RMSE {e_t:.4f} vs {e_4:.4f}, {span}", "holds": bool(e_t <= e_4)},
        {"claim": "ghosting: error in the recently-moved mask at most 1.5x the single frame's",
         "measured": f"moved-mask ao RMSE {g_t:.4f} vs {g_1:.4f} ({g_t / g_1:.3f}x), {span}",
         "holds": bool(g_t <= 1.5 * g_1)},
        {"claim": f"still: after {last['accumulated']} frames within 10% of one frame with 16x the budget",
         "measured": f"ao RMSE {last['ao_rmse']:.4f} vs {ref:.4f} at 16x {n}", "holds":
         bool(last["ao_rmse"] <= 1.1 * ref)},
    ]


COLUMNS = ["case", "run", "history", "frame", "budget", "accumulated", "ao_rmse", "moved_rmse", "moved_pixels",
           "noise_rmse"]


def write_csv(path: Path, rows: list[dict]) -> None:
    from ..io import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in COLUMNS})


def make_plot(rows: list[dict], out: Path, scene: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for run in sorted({r["run"] for r in rows if r["case"] == "orbit"}):
        sel = sorted((r for r in rows if r["case"] == "orbit" and r["run"] == run), key=lambda r: r["frame"])
        style = "-" if run.startswith("temporal") else "--"
        ax[0].plot([r["frame"] for r in sel], [r["ao_rmse"] for r in sel], style, label=run)
        ax[1].plot([r["frame"] for r in sel], [r["moved_rmse"] for r in sel], style, label=run)
    for run, style in (("single", "o--"), ("temporal", "^-")):
        sel = sorted((r for r in rows if r["case"] == "still" and r["run"].startswith(run)),
                     key=lambda r: r["budget"] * r["accumulated"])
        ax[2].plot([r["budget"] * r["accumulated"] for r in sel], [r["ao_rmse"] for r in sel], style, label=run)
    ax[0].set_title("orbit: ao RMSE vs truth")
    ax[1].set_title("orbit: ao RMSE in the recently-moved mask")
    ax[2].set_title("still: ao RMSE vs budget per frame x frames")
    ax[2].set_xscale("log", base=2)
    for a in ax[:2]:
        a.set_xlabel("frame")
    ax[2].set_xlabel("budget (multiples) x frames")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    name = f"temporal_{scene}.png"
    save_figure(fig, out / name, dpi=100)
    return name


def make_report(scene: str, rows, claims, plot: str, info, width, height, gt_rays, frames, device) -> str:
    from .validate import _table

    n = info["budget"]
    runs = sorted({r["run"] for r in rows if r["case"] == "orbit"}, key=lambda s: (s.startswith("t"), len(s), s))
    summary = [{"run": run, "ao_rmse": _orbit_mean(rows, run, "ao_rmse"),
                "moved_rmse": _orbit_mean(rows, run, "moved_rmse"), "noise_rmse": _orbit_mean(rows, run, "noise_rmse")}
               for run in runs]
    still = [r for r in rows if r["case"] == "still"]
    return "\n".join([
        f"# Temporal accumulation: {scene}\n",
        f"{width}x{height}, {frames}-frame orbit, truth {gt_rays} rays per pixel traced per frame, {n} "
        f"per frame (the budget), device {device}. Means over frames {SUMMARY_FROM}..{frames - 1}; `noise_rmse` is "
        f"against the single frame at 16x the budget (what accumulation can remove), `moved_rmse` inside the pixels that "
        f"animated meshes covered in the last {GHOST_FRAMES} frames.\n",
        "## Claims\n", _table(claims, ["claim", "measured", "holds"]), "\n## Orbit\n",
        _table(summary, ["run", "ao_rmse", "moved_rmse", "noise_rmse"]),
        f"\n## Still camera, still scene (history {info['still_history']})\n",
        _table(still, ["run", "budget", "accumulated", "ao_rmse"]), f"\n![{plot}]({plot})\n",
        "\n## All orbit rows\n", _table([r for r in rows if r["case"] == "orbit"], COLUMNS), ""])
