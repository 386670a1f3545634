"""``render()`` composes the stages and records per-stage times; it owns no algorithm itself.

    upload_scene -> rasterize -> resolve_gbuffer -> METHODS[method] -> deinterleave -> sh_lowpass
    [-> temporal.History.accumulate] -> shade [-> indirect.gather_groups -> deinterleave_indirect]
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import warp as wp

from .. import __version__, sh
from ..io import EXR_CHANNELS, split_channels
from ..scene.camera import Camera
from ..settings import AO_METHODS, Settings, resolve_radius
from . import indirect as bounce
from .filtering import (
    deinterleave,
    deinterleave_indirect,
    deinterleave_shade,
    deinterleave_shade_ao,
    lowpass_vector,
    sh_lowpass,
)
from .occlusion import METHODS, Frame, OcclusionResult
from .occlusion.horizon import reads_exit_layer
from .raster import DeviceScene, GBuffer, rasterize, resolve_gbuffer, upload
from .shading import (
    bent_normals,
    irradiance_quadric,
    shade_ambient_occlusion,
    shade_fused,
    shade_transfer,
    with_bounce,
)


@dataclass
class RenderResult:
    settings: Settings
    camera: Camera
    radius: float
    gbuffer: GBuffer
    occlusion: OcclusionResult | None
    rgb: wp.array | None  # (H, W) vec3 linear radiance; None for the G-buffer method
    bent_normal: wp.array | None = None
    # with Settings.indirect on: (H, W) vec3 the direct light alone and the one bounce alone; rgb is their sum
    direct: wp.array | None = None
    indirect: wp.array | None = None
    timings: dict = field(default_factory=dict)  # stage -> seconds
    prim_map: np.ndarray | None = None  # flattened triangle -> the scene files' triangle index (Scene.source_face_index)

    def channels(self) -> dict[str, np.ndarray]:
        """EXR channels named as in docs/conventions.md (camera space)."""
        g = self.gbuffer.numpy()
        prim = g["prim_index"]
        if self.prim_map is not None:  # name the file's triangles, counting the skipped degenerate ones
            prim = np.where(prim >= 0, self.prim_map[np.maximum(prim, 0)], -1)
        g["prim_index"] = prim.astype(np.float32)
        occ = self.occlusion
        layers = {"rgb": self.rgb, **g, "ao": None, "shV": None, "shT": None, "bent_normal": self.bent_normal,
                  "direct": self.direct, "indirect": self.indirect, "motion": self.gbuffer.motion}
        if occ is not None:
            layers.update(ao=occ.ao, shV=occ.shV, shT=occ.shT)
        nb = occ.bands * occ.bands if occ is not None else 0
        ch: dict[str, np.ndarray] = {}
        for name in EXR_CHANNELS:
            a = layers[name]
            if a is not None:
                ch.update(split_channels(name, a if isinstance(a, np.ndarray) else a.numpy(), nb))
        return ch

    def header(self) -> dict:
        """EXR header attributes (docs/conventions.md, "Output files"): the string attributes (camera
        JSON, method, samples, bands, radius, seed, gt_rays, software), and typed ones: worldToCamera
        (M44f, Imath's row-vector convention p_cam = p_world M: the transpose of Camera.view_matrix),
        cameraEye / cameraTarget / cameraUp (V3f), cameraFovY (degrees) / cameraNear / cameraFar
        (float), every Settings field as "settings.<name>" (int, float, string; booleans 0/1; radius
        the R used) and softwareVersion (the package version; OpenEXR drops an attribute named "version")."""
        s = self.settings
        c = self.camera
        typed = {"worldToCamera": np.ascontiguousarray(c.view_matrix().T, np.float32),
                 "cameraEye": np.asarray(c.eye, np.float32), "cameraTarget": np.asarray(c.target, np.float32),
                 "cameraUp": np.asarray(c.up, np.float32), "cameraFovY": float(c.fov_y_deg),
                 "cameraNear": float(c.near), "cameraFar": float(c.far), "softwareVersion": __version__}
        for f in fields(Settings):
            v = float(self.radius) if f.name == "radius" else getattr(s, f.name)
            typed[f"settings.{f.name}"] = int(v) if isinstance(v, bool) else v
        return {"camera": json.dumps(c.to_json_dict()), "method": s.method, "samples": str(s.samples),
                "bands": str(s.bands), "radius": repr(float(self.radius)), "seed": str(s.seed),
                "gt_rays": str(s.gt_rays), "software": "warp_sshao", **typed}

    def display_image(self, lighting=None) -> np.ndarray:
        """(H, W, 3) linear image for PNG: shaded RGB, else ao, else shaded normals. With `lighting`
        (the scene's) the shaded image shows its sky or environment where no geometry covers a pixel."""
        if self.rgb is not None:
            rgb = self.rgb.numpy()
            if lighting is None:
                return rgb
            empty = self.gbuffer.coverage.numpy() == 0
            if empty.any():
                rgb = rgb.copy()  # on the CPU .numpy() shares the render's buffer
                rays = self.camera.pixel_rays()[empty]
                world = (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ self.camera.view_rotation()
                rgb[empty] = lighting.background(world)
            return rgb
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


WARM_UP_SIZE = 16  # pixels per side of warm_up's frame: every kernel runs, in a few milliseconds
WARM_UP_RAYS = 16  # rays per pixel of its ray-traced frame (a runtime parameter of the same kernels)


def warm_up(scene, settings: Settings, camera: Camera | None = None, device=None, t: float = 0.0,
            dscene: DeviceScene | None = None, want_sh: bool = True) -> DeviceScene:
    """Render a WARM_UP_SIZE-square frame with `settings` so that every Warp module the frame needs is
    compiled and loaded (the first use compiles for seconds); a ``render`` after it times only its
    own work. Returns the uploaded scene, for that render to reuse."""
    camera = (camera or scene.camera).with_size(WARM_UP_SIZE, WARM_UP_SIZE)
    if dscene is None:
        dscene = upload(scene, t, device=device)
    render(scene, settings.with_(gt_rays=min(settings.gt_rays, WARM_UP_RAYS)), camera, t=t, dscene=dscene,
           want_sh=want_sh)
    return dscene


def render(scene, settings: Settings, camera: Camera | None = None, device=None, t: float = 0.0,
           dscene: DeviceScene | None = None, progress: bool = False, want_sh: bool = True,
           on_stage=None, history=None) -> RenderResult:
    """Render `scene` (a ``scene.Scene``) with `settings`; `camera` defaults to the scene's.

    `want_sh` False is for frames whose SH buffers nobody reads (PNG, animation, benchmark): shV and
    the bent normal are skipped, and SSSHO shades in its sampling kernel and filters the resulting
    (irradiance, ao) instead of the SH vectors, the second blur pass shading as it goes (its "shade"
    time is then 0). Blur, low-pass and the SH dot product are linear, so the image equals the
    SH-buffer path's (tested); only the stored shT is missing. SSAO's second blur pass always shades
    (``deinterleave_shade_ao``), as an engine would run it.
    `on_stage(name)` is called after each stage ("gbuffer", "sample", "filter", "shade", and with the
    screen-space bounce "indirect"), e.g. to
    drive a progress bar. `history` (``temporal.History``, screen-space methods): this frame takes
    the history's per-frame pattern, its filtered outputs are blended with the history (timed as
    "temporal") and become the next frame's; the filters then never shade in their last pass."""
    done = on_stage or (lambda _name: None)
    camera = camera or scene.camera
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if dscene is None:
        dscene = upload(scene, t, device=device)
    device = dscene.vertices.device
    timings["upload"] = time.perf_counter() - t0
    diag = scene_diagonal(scene)
    radius = scene_radius(scene, settings)
    g = render_gbuffer(dscene, camera, timings)
    if reads_exit_layer(settings):  # a stage of its own, so that "sample" times the kernel as bench does
        t0 = time.perf_counter()
        g.exit
        _sync(device)
        timings["exit_layer"] = time.perf_counter() - t0
    done("gbuffer")
    result = RenderResult(settings=settings, camera=camera, radius=radius, gbuffer=g, occlusion=None, rgb=None,
                          timings=timings, prim_map=scene.source_face_index())
    if settings.method == "gbuffer":
        return result

    t0 = time.perf_counter()
    screen_space = settings.method in ("ssao", "sshao", "ssdo", "gtao", "vbao")
    ao_only = settings.method in AO_METHODS
    nb = settings.bands * settings.bands
    lowpass = screen_space and settings.method == "sshao" and settings.lowpass_sigma_deg > 0.0
    g_l = lowpass_vector(settings.bands, math.radians(settings.lowpass_sigma_deg)) if lowpass else None
    light_sh = camera_light_sh(scene.lighting, camera, settings.bands)
    fused = None
    if settings.method == "sshao" and not want_sh:
        fused = light_sh * (np.array(g_l)[:nb, None] if lowpass else 1.0)
    bounce_on = settings.indirect == "on" and screen_space
    frame = Frame(camera=camera, radius=radius, light_sh=light_sh, scene=dscene, lighting=scene.lighting,
                  world_to_camera=camera.view_rotation(), progress=progress, scene_extent=diag, want_shv=want_sh,
                  fused_light=fused, record_steps=bounce_on)
    sample_settings = history.frame_settings(settings) if history else settings
    occ = sampled = METHODS[settings.method](g, frame, sample_settings)
    _sync(device)
    timings["sample"] = time.perf_counter() - t0
    done("sample")
    # the filter and shade passes return new buffers; they go into a new OcclusionResult (the frame's
    # result.occlusion), never into the method's own, which stays as it was sampled
    occ = result.occlusion = replace(occ, timings=dict(occ.timings))

    t0 = time.perf_counter()
    # SSAO's and the fused SSSHO frame's second blur pass shades too (deinterleave_shade_ao,
    # deinterleave_shade): their "shade" time is then 0
    shaded = screen_space and settings.deinterleave and (occ.lit is not None or ao_only) and history is None
    if shaded and occ.lit is not None:
        result.rgb, occ.ao = deinterleave_shade(occ.lit, g, radius)
        occ.lit = None
    elif shaded:
        result.rgb, occ.ao = deinterleave_shade_ao(occ.ao, g, radius, irradiance_quadric(light_sh, settings.bands))
        if occ.shV is not None:  # GTAO's and VBAO's bent normal
            occ.shV = deinterleave(occ.shV, g, radius)
    elif screen_space and settings.deinterleave:
        if occ.lit is not None:  # the fused SSSHO frame with a history: blended before shading
            occ.lit = deinterleave(occ.lit, g, radius)
        elif occ.shT is not None:  # ao follows from the filtered shT (band 0) when shading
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
    if history is not None:
        t0 = time.perf_counter()
        lit_shaded = history.accumulate(occ, g, scene, t, camera)
        if lit_shaded is not None:  # the fused frame's blend shaded too
            result.rgb, occ.ao = lit_shaded
            occ.lit = None
            shaded = True
        _sync(device)
        timings["temporal"] = time.perf_counter() - t0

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
    if occ.indirect is not None:  # the ray-traced bounce: rgb = direct + indirect
        result.direct, result.indirect = result.rgb, occ.indirect
        result.rgb = with_bounce(result.direct, result.indirect)
    if occ.shV is not None:
        result.bent_normal = bent_normals(occ.shV, g)
    _sync(device)
    timings["shade"] = time.perf_counter() - t0
    done("shade")
    if bounce_on:
        # the one bounce: the direct pass's occluded samples or steps replayed on this frame's direct
        # image, blurred like the direct terms
        t0 = time.perf_counter()
        e, groups = bounce.gather_groups(g, frame, sample_settings, result.rgb, sampled)
        result.direct = result.rgb
        if settings.deinterleave:  # the second blur pass adds the bounce to the direct light too
            result.indirect, result.rgb = deinterleave_indirect(e, g, radius, result.direct, groups)
        else:
            result.indirect, result.rgb = bounce.add_indirect(e, g, result.direct)
        _sync(device)
        timings["indirect"] = time.perf_counter() - t0
        done("indirect")
    return result
