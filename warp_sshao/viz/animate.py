"""``render --orbit``: the camera circles the scene's target while animated meshes move. Nothing is
precomputed between frames (the paper's point): every frame rasterizes, samples, filters and shades."""
from __future__ import annotations

import math
import time

import numpy as np

from ..scene.camera import Camera
from ..io import to_display, write_animation


def orbit_camera(camera: Camera, angle: float) -> Camera:
    """`camera` rotated by `angle` radians about the axis through its target along its up vector."""
    up = np.asarray(camera.up, float)
    up /= np.linalg.norm(up)
    target = np.asarray(camera.target, float)
    v = np.asarray(camera.eye, float) - target
    c, s = math.cos(angle), math.sin(angle)
    v_rot = v * c + np.cross(up, v) * s + up * np.dot(up, v) * (1 - c)  # Rodrigues
    return Camera(eye=tuple(target + v_rot), target=camera.target, up=camera.up, fov_y_deg=camera.fov_y_deg,
                  width=camera.width, height=camera.height, near=camera.near, far=camera.far)


def render_orbit(scene, camera, settings, device, out, frames: int, fps: float, progress=True,
                 exposure: float = 0.0) -> dict:
    from tqdm import tqdm

    from ..render.pipeline import render

    images, times = [], []
    for k in tqdm(range(frames), desc="frames", disable=not progress, leave=False):
        cam = orbit_camera(camera, 2.0 * math.pi * k / frames)
        t0 = time.perf_counter()
        res = render(scene, settings, cam, device=device, t=k / fps, want_sh=False)
        images.append(to_display(res.display_image(scene.lighting), tone=res.rgb is not None, exposure=exposure))
        times.append(time.perf_counter() - t0)
    write_animation(out, images, fps)
    steady = times[1:] if len(times) > 2 else times  # the first frame compiles kernels
    return {"frame": float(np.median(steady))}
