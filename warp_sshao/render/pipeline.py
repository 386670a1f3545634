"""``render()`` composes the stages and records per-stage times; it owns no algorithm itself.

    upload_scene -> rasterize -> resolve_gbuffer -> METHODS[method] -> deinterleave -> sh_lowpass -> shade
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .. import sh
from ..scene.camera import Camera
from .filtering import deinterleave, deinterleave_shade, deinterleave_shade_ao, lowpass_vector, sh_lowpass
from .occlusion import METHODS, Frame, OcclusionResult
from .raster import DeviceScene, GBuffer, rasterize, resolve_gbuffer, upload_scene
from ..settings import Settings, resolve_radius
from .shading import bent_normals, irradiance_quadric, shade_ambient_occlusion, shade_fused, shade_transfer


@dataclass
class RenderResult:
    settings: Settings
    camera: Camera
    radius: float
    gbuffer: GBuffer
    occlusion: OcclusionResult | None
    rgb: wp.array | None  # (H, W) vec3 linear radiance; None for the G-buffer method
    bent_normal: wp.array | None = None
    timings: dict = field(default_factory=dict)  # stage -> seconds
    prim_map: np.ndarray | None = None  # flattened triangle -> the scene files' triangle index (Scene.source_face_index)

    def channels(self) -> dict[str, np.ndarray]:
        """EXR channels named as in docs/conventions.md (camera space)."""
        g = self.gbuffer.numpy()
        ch: dict[str, np.ndarray] = {}
        if self.rgb is not None:
            rgb = self.rgb.numpy()
            ch.update({"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]})
        ch["A"] = g["coverage"]
        ch["Z"] = g["depth"]
        for name in ("position", "sh_normal", "geo_normal"):
            for k, axis in enumerate("XYZ"):
                ch[f"{name}.{axis}"] = g[name][..., k]
        for k, c in enumerate("RGB"):
            ch[f"albedo.{c}"] = g["albedo"][..., k]
        prim = g["prim_index"]
        if self.prim_map is not None:  # name the file's triangles, counting the skipped degenerate ones
            prim = np.where(prim >= 0, self.prim_map[np.maximum(prim, 0)], -1)
        ch["prim_index"] = prim.astype(np.float32)
        occ = self.occlusion
        if occ is not None:
            ch["ao"] = occ.ao.numpy()
            nb = occ.bands * occ.bands
            for name, arr in (("shV", occ.shV), ("shT", occ.shT)):
                if arr is not None:
                    a = arr.numpy()
                    for k in range(nb):
                        ch[f"{name}.{k}"] = a[..., k]
        if self.bent_normal is not None:
            b = self.bent_normal.numpy()
            for k, axis in enumerate("XYZ"):
                ch[f"bent_normal.{axis}"] = b[..., k]
        return ch

    def header(self) -> dict[str, str]:
        s = self.settings
        return {"camera": json.dumps(self.camera.to_json_dict()), "method": s.method, "samples": str(s.samples),
                "bands": str(s.bands), "radius": repr(float(self.radius)), "seed": str(s.seed),
                "gt_rays": str(s.gt_rays), "software": "warp_sshao"}

    def display_image(self) -> np.ndarray:
        """(H, W, 3) linear image for PNG: shaded RGB, else ao, else shaded normals."""
        if self.rgb is not None:
            return self.rgb.numpy()
        if self.occlusion is not None:
            return np.repeat(self.occlusion.ao.numpy()[..., None], 3, axis=2)
        g = self.gbuffer.numpy()
        # normals as colours, lit by a head light so shapes read
        n = g["sh_normal"]
        return (0.5 * n + 0.5) * g["coverage"][..., None] ** 2.2


def scene_diagonal(scene) -> float:
    lo, hi = scene.bounds()
    return float(np.linalg.norm(np.subtract(hi, lo)))


def scene_radius(scene, settings: Settings) -> float:
    """The occlusion radius R for `scene`: the setting, else the scene file's, else 10% of the
    bounding-box diagonal (settings.resolve_radius)."""
    return resolve_radius(settings, scene_diagonal(scene), (scene.settings or {}).get("radius"))


def _sync(device) -> None:
    wp.synchronize_device(device)


def camera_light_sh(lighting, camera: Camera, bands: int) -> np.ndarray:
    """Lighting SH projected in world space, rotated into camera space once per frame."""
    return sh.rotate(lighting.sh(bands), camera.view_rotation())


def render_gbuffer(dscene: DeviceScene, camera: Camera, timings: dict | None = None) -> GBuffer:
    timings = {} if timings is None else timings
    device = dscene.vertices.device
    t0 = time.perf_counter()
    vis = rasterize(dscene, camera)
    _sync(device)
    t1 = time.perf_counter()
    g = resolve_gbuffer(vis, dscene)
    _sync(device)
    timings["raster"] = t1 - t0
    timings["resolve"] = time.perf_counter() - t1
    return g


def render(scene, settings: Settings, camera: Camera | None = None, device=None, t: float = 0.0,
           dscene: DeviceScene | None = None, progress: bool = False, want_sh: bool = True,
           on_stage=None) -> RenderResult:
    """Render `scene` (a ``scene.Scene``) with `settings`; `camera` defaults to the scene's.

    `want_sh` False is for frames whose SH buffers nobody reads (PNG, animation, benchmark): shV and
    the bent normal are skipped, and SSSHO shades in its sampling kernel and filters the resulting
    (irradiance, ao) instead of the SH vectors, the second blur pass shading as it goes (its "shade"
    time is then 0). Blur, low-pass and the SH dot product are linear, so the image equals the
    SH-buffer path's (tested); only the stored shT is missing. SSAO's second blur pass always shades
    (``deinterleave_shade_ao``), as an engine would run it.
    `on_stage(name)` is called after each stage ("gbuffer", "sample", "filter", "shade"), e.g. to
    drive a progress bar."""
    done = on_stage or (lambda _name: None)
    camera = camera or scene.camera
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if dscene is None:
        dscene = upload_scene(*scene.flatten(t), device=device)
    device = dscene.vertices.device
    timings["upload"] = time.perf_counter() - t0
    diag = scene_diagonal(scene)
    radius = scene_radius(scene, settings)
    g = render_gbuffer(dscene, camera, timings)
    done("gbuffer")
    result = RenderResult(settings=settings, camera=camera, radius=radius, gbuffer=g, occlusion=None, rgb=None,
                          timings=timings, prim_map=scene.source_face_index())
    if settings.method == "gbuffer":
        return result

    t0 = time.perf_counter()
    screen_space = settings.method in ("ssao", "sshao", "ssdo", "gtao", "vbao")
    ao_only = settings.method in ("ssao", "gtao", "vbao")  # shaded ao x unshadowed SH irradiance
    nb = settings.bands * settings.bands
    lowpass = screen_space and settings.method == "sshao" and settings.lowpass_sigma_deg > 0.0
    g_l = lowpass_vector(settings.bands, math.radians(settings.lowpass_sigma_deg)) if lowpass else None
    light_sh = camera_light_sh(scene.lighting, camera, settings.bands)
    fused = None
    if settings.method == "sshao" and not want_sh:
        fused = light_sh * (np.array(g_l)[:nb, None] if lowpass else 1.0)
    frame = Frame(camera=camera, radius=radius, light_sh=light_sh, scene=dscene, lighting=scene.lighting,
                  world_to_camera=camera.view_rotation(), progress=progress, scene_extent=diag, want_shv=want_sh,
                  fused_light=fused)
    occ = METHODS[settings.method](g, frame, settings)
    _sync(device)
    timings["sample"] = time.perf_counter() - t0
    done("sample")
    result.occlusion = occ

    t0 = time.perf_counter()
    # SSAO's and the fused SSSHO frame's second blur pass shades too (deinterleave_shade_ao,
    # deinterleave_shade): their "shade" time is then 0
    shaded = screen_space and settings.deinterleave and (occ.lit is not None or ao_only)
    if shaded and occ.lit is not None:
        result.rgb, occ.ao = deinterleave_shade(occ.lit, g, radius)
        occ.lit = None
    elif shaded:
        result.rgb, occ.ao = deinterleave_shade_ao(occ.ao, g, radius, irradiance_quadric(light_sh, settings.bands))
        if occ.shV is not None:  # GTAO's and VBAO's bent normal
            occ.shV = deinterleave(occ.shV, g, radius)
    elif screen_space and settings.deinterleave:
        if occ.shT is not None:  # ao follows from the filtered shT (band 0) when shading
            occ.shT = deinterleave(occ.shT, g, radius, g_l)
            if occ.shV is not None:
                occ.shV = deinterleave(occ.shV, g, radius, g_l)
        else:
            occ.ao = deinterleave(occ.ao, g, radius)
        if occ.radiance is not None:
            occ.radiance = deinterleave(occ.radiance, g, radius)
    elif lowpass and occ.shT is not None:
        sigma = math.radians(settings.lowpass_sigma_deg)
        occ.shT = sh_lowpass(occ.shT, occ.bands, sigma)
        if occ.shV is not None:
            occ.shV = sh_lowpass(occ.shV, occ.bands, sigma)
    _sync(device)
    timings["filter"] = time.perf_counter() - t0
    done("filter")

    t0 = time.perf_counter()
    if shaded:
        pass
    elif occ.radiance is not None:
        result.rgb = occ.radiance
    elif occ.lit is not None:
        result.rgb, occ.ao = shade_fused(occ.lit, g)
    elif occ.shT is not None:
        result.rgb, occ.ao = shade_transfer(occ.shT, g, light_sh, occ.bands)
    else:
        result.rgb = shade_ambient_occlusion(occ.ao, g, light_sh, settings.bands)
    if occ.shV is not None:
        result.bent_normal = bent_normals(occ.shV, g)
    _sync(device)
    timings["shade"] = time.perf_counter() - t0
    done("shade")
    return result
