"""How much of the truth's occlusion the G-buffer cannot show: for the pixels where an estimator is
too bright, the share of the occluding rays whose first hit (within R) is hidden from the camera.

    python tools/hidden_occluders.py figure1 [--width 320 --height 240 --rays 256 --worst 400]

Independent of the renderer's ray tracer: trimesh casts cosine-distributed rays from each chosen
pixel's surface point; a hit counts as visible when it projects onto a covered pixel whose G-buffer
depth is within 2% of its own. Prints, per mesh of the chosen pixels, their mean ao error against
the ray-traced truth and the share of occluding rays that hit visible surfaces, then which meshes the
hidden hits land on.
"""
import argparse
import collections

import numpy as np
import trimesh

from warp_sshao.render.pipeline import render
from warp_sshao.runtime.parallel import quiet_warp
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings

DEPTH_TOLERANCE = 0.02


def cosine_dirs(n: np.ndarray, k: int, rng) -> np.ndarray:
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    u1, u2 = rng.random(k), rng.random(k)
    r, phi = np.sqrt(u1), 2.0 * np.pi * u2
    return (r * np.cos(phi))[:, None] * a + (r * np.sin(phi))[:, None] * b + np.sqrt(1.0 - u1)[:, None] * n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", nargs="?", default="figure1")
    ap.add_argument("--method", default="sshao")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--rays", type=int, default=256, help="rays per chosen pixel")
    ap.add_argument("--truth-rays", type=int, default=1024)
    ap.add_argument("--worst", type=int, default=400, help="how many of the most under-occluded pixels")
    a = ap.parse_args()
    quiet_warp()
    scene = load_scene(a.scene)
    cam = scene.camera.with_size(a.width, a.height)
    est = render(scene, Settings(method=a.method), cam)
    truth = render(scene, Settings(method="gt", gt_rays=a.truth_rays, bands=1), cam)
    g = est.gbuffer.numpy()
    cov = g["coverage"] > 0
    err = np.where(cov, est.occlusion.ao.numpy() - truth.occlusion.ao.numpy(), -np.inf)
    idx = np.argsort(err.ravel())[::-1][:a.worst]
    rows, cols = np.unravel_index(idx, err.shape)

    v, f, *_ = scene.flatten(0.0)
    caster = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f), process=False).ray
    mesh_of = np.repeat(np.arange(len(scene.meshes)), [m.n_triangles for m in scene.meshes])
    names = [m.name for m in scene.meshes]
    view = cam.view_matrix()
    to_world = np.linalg.inv(view)
    h, w = cov.shape
    th = cam.tan_half_fov
    rng = np.random.default_rng(0)
    per_mesh = collections.defaultdict(lambda: [0, 0, []])  # occluding rays, visible ones, errors
    hidden = collections.Counter()
    for r, c in zip(rows, cols):
        x = (to_world @ np.r_[g["position"][r, c], 1.0])[:3]
        n = to_world[:3, :3] @ g["sh_normal"][r, c]
        d = cosine_dirs(n, a.rays, rng)
        o = np.repeat((x + 1e-4 * n)[None], a.rays, 0)
        loc, ray, tri = caster.intersects_location(o, d, multiple_hits=False)
        near = np.linalg.norm(loc - o[ray], axis=1) < truth.radius
        q = (view @ np.c_[loc[near], np.ones(near.sum())].T).T[:, :3]
        z = np.minimum(q[:, 2], -1e-9)
        fc = (q[:, 0] / -z / (th * cam.aspect) + 1.0) * 0.5 * w
        fr = (1.0 - q[:, 1] / -z / th) * 0.5 * h
        ic, ir = np.clip(fc.astype(int), 0, w - 1), np.clip(fr.astype(int), 0, h - 1)
        seen = ((q[:, 2] < 0) & (fc >= 0) & (fc < w) & (fr >= 0) & (fr < h) & cov[ir, ic]
                & (np.abs(g["position"][ir, ic, 2] - q[:, 2]) < DEPTH_TOLERANCE * np.abs(q[:, 2])))
        own = names[mesh_of[g["prim_index"][r, c]]]
        per_mesh[own][0] += len(q)
        per_mesh[own][1] += int(seen.sum())
        per_mesh[own][2].append(err[r, c])
        hidden.update((own, names[m]) for m in mesh_of[tri[near][~seen]])
    occ = sum(p[0] for p in per_mesh.values())
    vis = sum(p[1] for p in per_mesh.values())
    print(f"{a.scene} {a.width}x{a.height}, {a.method} at its defaults, the {len(rows)} pixels it makes brightest "
          f"against a {a.truth_rays}-ray truth (mean ao error {err.ravel()[idx].mean():+.3f}): "
          f"{vis / max(occ, 1):.0%} of their {occ} occluding rays hit surfaces the G-buffer shows")
    for own, (o, s, e) in sorted(per_mesh.items(), key=lambda kv: -len(kv[1][2])):
        print(f"  on {own}: {len(e)} pixels, mean error {np.mean(e):+.3f}, visible occluders {s / max(o, 1):.0%}")
    for (own, by), k in hidden.most_common(6):
        print(f"  hidden hits: pixels on {own}, occluder {by}: {k} rays")


if __name__ == "__main__":
    main()
