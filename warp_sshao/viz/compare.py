"""``render --compare``: several methods side by side with labels and a close-up, like the seed's
Figure 1 (basic SSAO, the proposed method, a side-by-side close-up). With ``--indirect`` a method with
a screen-space bounce is shown without and with it (the close-up pairs the two when it comes first),
a ray-traced one with its bounce (on-screen senders with ``--onscreen-emitters``), the others as they are."""
from __future__ import annotations

import time

import numpy as np

from ..io import label_image, to_display, write_png
from ..settings import INDIRECT_METHODS, RAY_TRACED

LABELS = {"ssao": "SSAO + SH light", "sshao": "SSSHO (proposed)", "ssdo": "SSDO", "gt": "ray-traced SH truth",
          "reference": "ray-traced reference"}


def label_of(name: str) -> str:
    method, plus, rest = name.partition(" + ")
    return LABELS.get(method, method) + plus + rest


def closeup_window(ao: np.ndarray, coverage: np.ndarray, frac: float = 1 / 3) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1) of a window around the most occluded covered region."""
    h, w = ao.shape
    wh, ww = max(4, int(h * frac)), max(4, int(w * frac))
    darkness = np.where(coverage > 0, 1.0 - ao, 0.0)
    c = np.cumsum(np.cumsum(np.pad(darkness, ((1, 0), (1, 0))), 0), 1)
    sums = c[wh:, ww:] - c[:-wh, ww:] - c[wh:, :-ww] + c[:-wh, :-ww]
    r, q = np.unravel_index(np.argmax(sums), sums.shape)
    return int(r), int(r + wh), int(q), int(q + ww)


def panels_of(methods: list[str], settings) -> list[tuple[str, object]]:
    """(name, settings) of each panel: `settings` with each method, the bounce as the module says."""
    out = []
    for m in methods:
        if settings.indirect == "off" or m not in INDIRECT_METHODS:
            out.append((m, settings.with_(method=m, indirect="off")))
        elif m in RAY_TRACED:
            out.append((m + (" + bounce, on-screen senders" if settings.indirect == "onscreen" else " + bounce"),
                        settings.with_(method=m)))
        else:
            out += [(m, settings.with_(method=m, indirect="off")), (m + " + bounce", settings.with_(method=m, indirect="on"))]
    return out


def render_comparison(scene, camera, settings, methods, device, out, progress=True, exposure: float = 0.0) -> dict:
    from tqdm import tqdm

    from ..render.pipeline import render, warm_up

    results, timings = {}, {}
    dscene = None
    entries = panels_of(methods, settings)
    for name, s in tqdm(entries, desc="methods", disable=not progress, leave=False):
        dscene = warm_up(scene, s, camera, device, dscene=dscene, want_sh=False)
        t0 = time.perf_counter()
        results[name] = render(scene, s, camera, device=device, dscene=dscene, progress=progress, want_sh=False)
        timings[name] = time.perf_counter() - t0
    shown = {m: to_display(r.display_image(scene.lighting), exposure=exposure) for m, r in results.items()}
    panels = [label_image(img, label_of(m)) for m, img in shown.items()]
    names = list(results)
    first = results[names[0]]
    r0, r1, c0, c1 = closeup_window(first.occlusion.ao.numpy(), first.gbuffer.coverage.numpy())
    pair = names[:2]
    crops = [shown[m][r0:r1, c0:c1] for m in pair]
    crop = np.concatenate(crops, axis=1)
    h = camera.height
    scale = max(1, h // crop.shape[0])
    crop = np.repeat(np.repeat(crop, scale, 0), scale, 1)[:h]
    pad = np.zeros((h, crop.shape[1], 3), np.uint8)
    pad[: crop.shape[0]] = crop
    panels.append(label_image(pad, "close-up: " + " | ".join(pair)))
    # mark the close-up window on the first panel
    frame = panels[0].copy()
    frame[r0, c0:c1] = frame[r1 - 1, c0:c1] = (255, 64, 64)
    frame[r0:r1, c0] = frame[r0:r1, c1 - 1] = (255, 64, 64)
    panels[0] = frame
    gap = np.full((h, 4, 3), 255, np.uint8)
    row = panels[0]
    for p in panels[1:]:
        row = np.concatenate([row, gap, p], axis=1)
    write_png(out, row)
    return timings
