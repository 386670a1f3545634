"""Equal-error speed against ray tracing (``bench --equal-error``): how much faster a screen-space
frame is than Embree tracing ambient occlusion to the same error.

For each screen-space estimator at its defaults: the AO RMSE of its frame (the filtered ao the frame
shows) against a ray-traced truth (``gt`` with `truth_rays` rays per pixel, cosine-weighted AO within
the radius R), over the covered pixels. Then Embree (embreex) traces cosine-distributed rays within
R, K per pixel, its AO the fraction of unoccluded rays, with K increased until its RMSE against the
same truth is no larger; the speedup is the time of that Embree run over the estimator's frame,
both on all cores. The best estimator is the one of lowest RMSE (of equal ones, the faster).
"""
from __future__ import annotations

import math
import time

import numpy as np

# Not screen-space AO estimators of their own: the ray-traced methods, and SSDO, whose ao is SSAO's
# (the same samples and test; it adds directional light).
NOT_ESTIMATORS = ("gt", "reference", "ssdo")
RAYS_PER_BATCH = 1 << 21  # rays per Embree call: bounded memory (24 bytes a ray) at any K


def default_estimators() -> list[str]:
    """The screen-space AO estimators of the method registry."""
    from ..render.occlusion import METHODS

    return [m for m in METHODS if m not in NOT_ESTIMATORS]


def rmse(ao: np.ndarray, truth: np.ndarray, covered: np.ndarray) -> float:
    d = ao[covered].astype(np.float64) - truth[covered]
    return float(np.sqrt(np.mean(d * d)))


def cosine_rays(position: np.ndarray, sh_normal: np.ndarray, geo_normal: np.ndarray, k: int,
                rng: np.random.Generator, offset: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """K cosine-distributed directions about each shading normal (Malley: uniform on the disk, lifted
    to the hemisphere), from points offset along the geometric normal; (P * K, 3) float32 each."""
    n = sh_normal.astype(np.float64)
    u = rng.random((len(n), k, 2))
    r = np.sqrt(u[..., 0])
    phi = 2.0 * math.pi * u[..., 1]
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u[..., 0]))], -1)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)  # orthonormal frame (Duff et al. 2017)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    dirs = local[..., 0:1] * t[:, None] + local[..., 1:2] * bt[:, None] + local[..., 2:3] * n[:, None]
    depth = np.maximum(-position[:, 2], 1.0)
    origins = np.repeat((position + geo_normal * (offset * depth)[:, None])[:, None], k, axis=1)
    return origins.reshape(-1, 3).astype(np.float32), dirs.reshape(-1, 3).astype(np.float32)


_WORKER: dict = {}


def _worker_init(tris, pos, n, ng, max_t):
    from embreex import mesh_construction, rtcore_scene

    scene = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(scene, tris)
    _WORKER.update(scene=scene, pos=pos, n=n, ng=ng, max_t=max_t)


def _worker_trace(job):
    """Open fractions of the worker's batches and its seconds in Embree (ray generation excluded)."""
    batches, k, seed = job
    w, out, sec = _WORKER, [], 0.0
    for i, (b, e) in batches:
        o, d = cosine_rays(w["pos"][b:e], w["n"][b:e], w["ng"][b:e], k, np.random.default_rng((seed, k, i)))
        t0 = time.perf_counter()
        ids = w["scene"].run(o, d, dists=np.full(len(o), w["max_t"], np.float32))
        sec += time.perf_counter() - t0
        out.append((b, e, (np.asarray(ids) < 0).reshape(e - b, k).mean(axis=1)))
    return out, sec


class EmbreeAO:
    """Cosine-weighted AO by Embree on a G-buffer's covered pixels, on `workers` processes (embreex
    holds the GIL while it traces, so threads would run one at a time), each with its own copy of
    the scene, built once."""

    def __init__(self, gbuffer, vertices: np.ndarray, faces: np.ndarray, radius: float, workers: int, seed: int):
        import multiprocessing

        g = gbuffer.numpy()
        self.covered = g["coverage"] > 0
        self.px = int(self.covered.sum())
        max_t = min(radius, 3.0e38) if math.isfinite(radius) else 3.0e38
        self.workers, self.seed = workers, seed
        ctx = multiprocessing.get_context("spawn")
        self.pool = ctx.Pool(workers, _worker_init, (vertices[faces].astype(np.float32),
                                                      *(g[k][self.covered] for k in ("position", "sh_normal", "geo_normal")),
                                                      max_t))

    def close(self) -> None:
        self.pool.terminate()

    def ao(self, k: int) -> tuple[np.ndarray, float]:
        """(H, W) AO from K rays per pixel, and the seconds of the run: the busiest worker's time in
        Embree (ray generation, numpy here, excluded)."""
        per = max(1, RAYS_PER_BATCH // k)
        batches = list(enumerate((b, min(self.px, b + per)) for b in range(0, self.px, per)))
        jobs = [(batches[w::self.workers], k, self.seed) for w in range(self.workers)]
        open_frac = np.zeros(self.px)
        seconds = 0.0
        for parts, sec in self.pool.map(_worker_trace, jobs):
            seconds = max(seconds, sec)
            for b, e, frac in parts:
                open_frac[b:e] = frac
        out = np.zeros(self.covered.shape)
        out[self.covered] = open_frac
        return out, seconds


def rays_to_match(embree: EmbreeAO, truth: np.ndarray, target: float, max_rays: int = 4096,
                  progress=None) -> dict:
    """The fewest rays per pixel K (doubling, then bisection) at which Embree's AO RMSE against
    `truth` is <= `target`, with that run's RMSE and trace time; None where max_rays does not reach it."""
    cache: dict[int, tuple[float, float]] = {}

    def err(k: int) -> float:
        if k not in cache:
            ao, sec = embree.ao(k)
            cache[k] = (rmse(ao, truth, embree.covered), sec)
            if progress:
                progress(f"Embree {k} rays/pixel: RMSE {cache[k][0]:.4f}, {sec * 1e3:.0f} ms")
        return cache[k][0]

    hi = 1
    while err(hi) > target:
        if hi >= max_rays:
            return {"rays_per_pixel": None, "rmse": cache[hi][0], "seconds": None}
        hi = min(2 * hi, max_rays)
    lo = hi // 2  # err(lo) > target (or lo == 0)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if err(mid) <= target:
            hi = mid
        else:
            lo = mid
    return {"rays_per_pixel": hi, "rmse": cache[hi][0], "seconds": cache[hi][1]}


def equal_error(scene, camera, settings, device, estimators: list[str], truth_rays: int, repeat: int,
                threads: int, progress=None) -> dict:
    """The equal-error comparison for each estimator (``rays_to_match``), its frame's median time of
    `repeat`, and the best estimator's speedup."""
    from ..render.occlusion import METHODS, Frame
    from ..render.pipeline import camera_light_sh, render_gbuffer, scene_diagonal, scene_radius
    from ..render.raster import upload
    from .peers import camera_space_triangles

    ds = upload(scene, 0.0, device=device)
    radius = scene_radius(scene, settings)
    g = render_gbuffer(ds, camera)
    covered = g.coverage.numpy() > 0
    if progress:
        progress(f"truth: gt, {truth_rays} rays per pixel, {int(covered.sum())} pixels")
    frame = Frame(camera=camera, radius=radius, light_sh=camera_light_sh(scene.lighting, camera, 1), scene=ds,
                  lighting=scene.lighting, world_to_camera=camera.view_rotation(), scene_extent=scene_diagonal(scene),
                  want_shv=False, progress=progress is not None)
    truth = METHODS["gt"](g, frame, settings.with_(bands=1, gt_rays=truth_rays)).ao.numpy().astype(np.float64)
    v, f = camera_space_triangles(ds, camera)
    embree = EmbreeAO(g, v, f, radius, threads, settings.seed)
    results = {}
    try:
        results = _compare(scene, camera, settings, device, estimators, ds, covered, truth, embree, repeat, progress)
    finally:
        embree.close()
    # lowest RMSE; a tie (SSSHO's ao is SSAO's, from the same samples) goes to the faster frame
    best = min(results, key=lambda m: (round(results[m]["rmse"], 6), results[m]["frame_ms"]))
    return {"truth_rays_per_pixel": truth_rays, "estimators": results, "best": best,
            "equal_error_speedup_vs_embree": results[best]["speedup_vs_embree"]}


def _compare(scene, camera, settings, device, estimators, ds, covered, truth, embree, repeat, progress) -> dict:
    import warp as wp

    from ..render.pipeline import render
    from .bench import median_time

    sync = lambda: wp.synchronize_device(device)  # noqa: E731
    results = {}
    for m in estimators:
        s = settings.with_(method=m)
        res = render(scene, s, camera, device=device, dscene=ds, want_sh=False)
        err = rmse(res.occlusion.ao.numpy(), truth, covered)
        frame_s = median_time(lambda: render(scene, s, camera, device=device, dscene=ds, want_sh=False), repeat, sync)
        if progress:
            progress(f"{m}: AO RMSE {err:.4f}, frame {frame_s * 1e3:.1f} ms")
        match = rays_to_match(embree, truth, err, progress=progress)
        results[m] = {"rmse": err, "frame_ms": frame_s * 1e3, "embree_rays_per_pixel": match["rays_per_pixel"],
                      "embree_rmse": match["rmse"],
                      "embree_ms": None if match["seconds"] is None else match["seconds"] * 1e3,
                      "speedup_vs_embree": None if match["seconds"] is None else match["seconds"] / frame_s}
    return results


def format_equal_error(e: dict) -> str:
    lines = [f"equal error against Embree (AO RMSE vs a {e['truth_rays_per_pixel']}-ray truth, all cores):"]
    for m, r in e["estimators"].items():
        if r["embree_rays_per_pixel"] is None:
            lines.append(f"  {m:<8} RMSE {r['rmse']:.4f}  frame {r['frame_ms']:.1f} ms  Embree does not reach it")
            continue
        lines.append(f"  {m:<8} RMSE {r['rmse']:.4f}  frame {r['frame_ms']:.1f} ms  Embree {r['embree_rays_per_pixel']} "
                     f"rays/pixel (RMSE {r['embree_rmse']:.4f}) {r['embree_ms']:.0f} ms  speedup {r['speedup_vs_embree']:.1f}x")
    sp = e["equal_error_speedup_vs_embree"]
    lines.append(f"  best: {e['best']}, equal_error_speedup_vs_embree "
                 + ("n/a" if sp is None else f"{sp:.1f}x"))
    return "\n".join(lines)
