"""``warp-sshao inspect``: a 3D (pyvista) view of one frame in WORLD space.

Shows the scene meshes, the camera frustum with the rendered image on its image plane, the G-buffer as
a point cloud (coloured by ao or by the shaded colour) and, at each chosen pixel, the occlusion
function V (or the transfer T) as a 3D lobe: a sphere around the surface point whose radius in the
direction w is the SH reconstruction max(0, sum_k c_k Y_k(R_view w)) (the per-pixel SH vectors are in
camera space, so a world direction w is evaluated at R_view w). The screen-space method's lobe is solid,
the ray-traced truth's ("gt", same camera, ``settings.gt_rays``) is a wireframe at the same place, both
on one scale: an open pixel's lobe reaches ``lobe size`` along its normal, so an occluded pixel's lobe
is visibly smaller. Arrows: the shading normal and the bent normals. A text overlay lists pixel, ao of
both and R.

With ``--screenshot FILE.png`` the view is rendered off screen and written; otherwise a window opens in
which a left click on a surface or on the image plane picks the pixel to inspect.

Library entry points (also used by the tests): ``inspect_data()`` renders the method and the truth once,
``build_plotter()`` makes the pyvista plotter with any layer switched off, ``screen_coords()`` projects
world points into a plotter's screenshot, ``pick_pixel()`` maps a world point to a covered pixel.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import InputError

LOBE_RESOLUTION = 40  # theta and phi resolution of a lobe's sphere mesh
GT_WIRE_RESOLUTION = 20  # the same for the truth's wireframe lobe
MAX_POINTS = 40_000  # G-buffer point cloud size cap
METHOD_COLOR = "orange"
GT_COLOR = "deepskyblue"
NORMAL_COLOR = "lime"
BENT_COLOR = "red"
GT_BENT_COLOR = "blue"
FRUSTUM_COLOR = "yellow"
BACKGROUND = (0.1, 0.1, 0.12)


# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------
@dataclass
class Occ:
    """One method's per-pixel numpy outputs (camera space); sh entries may be None (ssao, ssdo)."""
    name: str
    ao: object  # (H, W)
    shV: object = None  # (H, W, bands^2)
    shT: object = None
    bent: object = None  # (H, W, 3) camera-space bent normal


@dataclass
class InspectData:
    scene: object
    camera: object
    settings: object
    radius: float
    bands: int
    coverage: object  # (H, W) bool
    position: object  # (H, W, 3) WORLD
    normal: object  # (H, W, 3) WORLD shading normal
    images: dict  # "ao" / "shaded" -> (H, W, 3) uint8 sRGB of the method
    method: Occ
    gt: Occ | None
    timings: dict = field(default_factory=dict)

    @property
    def rot(self):
        """World -> camera rotation (rows r, u, -f)."""
        return self.camera.view_rotation()

    @property
    def eye(self):
        import numpy as np

        return np.asarray(self.camera.eye, np.float64)

    def to_world_dirs(self, d_cam):
        return d_cam @ self.rot  # R^T d for row vectors

    def ao_text(self, pixel) -> str:
        i, j = pixel
        s = f"ao {self.method.name} {self.method.ao[j, i]:.3f}"
        if self.gt is not None and self.gt is not self.method:
            s += f", gt {self.gt.ao[j, i]:.3f}"
        return s


def _occ_numpy(name: str, result, bands: int) -> Occ:
    import numpy as np

    occ = result.occlusion
    h, w = result.gbuffer.shape
    nb = bands * bands

    def sh(arr):
        if arr is None or tuple(arr.shape) != (h, w):
            return None
        return np.asarray(arr.numpy(), np.float64)[..., :nb]

    bent = result.bent_normal.numpy().astype(np.float64) if result.bent_normal is not None else None
    return Occ(name, occ.ao.numpy().astype(np.float64), sh(occ.shV), sh(occ.shT), bent)


def check_pixels(pixels, camera, coverage=None, label: str = "--pixel") -> None:
    """InputError naming the first pixel outside the image or (with coverage) not covered."""
    for i, j in pixels:
        if not (0 <= i < camera.width and 0 <= j < camera.height):
            raise InputError(f"{label} {i},{j}: outside the {camera.width}x{camera.height} image "
                             f"(expected column 0..{camera.width - 1}, row 0..{camera.height - 1})")
        if coverage is not None and not coverage[j, i]:
            raise InputError(f"{label} {i},{j}: no geometry covers this pixel (background); pick a covered pixel")


def inspect_data(scene, camera, settings, device=None, pixels=None, with_gt: bool = True,
                 pixel_label: str = "--pixel") -> InspectData:
    """Render `settings.method` (with shV) and, unless it is ray-traced itself, the truth "gt" at the same
    camera; `pixels` (if given) are validated (InputError) before the truth is traced."""
    import time

    import numpy as np

    from ..io import to_display
    from ..render.pipeline import render

    if settings.method == "gbuffer":
        raise InputError("--method gbuffer has no occlusion to inspect; use ssao, sshao, ssdo, gt or reference")
    if pixels:
        check_pixels(pixels, camera, label=pixel_label)
    timings = {}
    t0 = time.perf_counter()
    res = render(scene, settings, camera, device=device, want_sh=True)
    timings[settings.method] = time.perf_counter() - t0
    g = res.gbuffer.numpy()
    coverage = g["coverage"] > 0
    if pixels:
        check_pixels(pixels, camera, coverage, pixel_label)
    bands = res.occlusion.bands if res.occlusion.shT is not None else settings.bands
    method = _occ_numpy(settings.method, res, bands)
    gt = None
    if settings.method in ("gt", "reference"):
        gt = method
    elif with_gt:
        t0 = time.perf_counter()
        res_gt = render(scene, settings.with_(method="gt"), camera, device=device, want_sh=True)
        timings["gt"] = time.perf_counter() - t0
        gt = _occ_numpy("gt", res_gt, bands)
    rot = camera.view_rotation()
    eye = np.asarray(camera.eye, np.float64)
    pos = g["position"].astype(np.float64) @ rot + eye
    nrm = g["sh_normal"].astype(np.float64) @ rot
    ao_img = np.where(coverage, method.ao, 0.0)
    images = {"ao": to_display(ao_img, tone=False),
              "shaded": to_display(res.rgb.numpy()) if res.rgb is not None else to_display(ao_img, tone=False)}
    return InspectData(scene, camera, settings, float(res.radius), int(bands), coverage, pos, nrm, images,
                       method, gt, timings)


# ----------------------------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------------------------
LOBE_LENGTH_R = 1.0  # an open pixel's lobe reaches this many R along its normal ...
LOBE_LENGTH_MAX = 0.25  # ... but at most this fraction of the eye-target distance (R = inf would hide the scene)


def lobe_size(data: InspectData, scale: float = 1.0) -> float:
    """World length of an open pixel's lobe along its normal: LOBE_LENGTH_R R, at most LOBE_LENGTH_MAX
    of the eye-target distance, times `scale` (figure1: 0.5 world units, readable in the overview)."""
    import math

    import numpy as np

    d = float(np.linalg.norm(np.subtract(data.camera.target, data.camera.eye)))
    r = data.radius if math.isfinite(data.radius) else d
    return float(scale) * min(LOBE_LENGTH_R * r, LOBE_LENGTH_MAX * d)


def open_value(kind: str, bands: int) -> float:
    """The band-limited reconstruction of an OPEN pixel's V (hemisphere) or T (clamped cosine / pi)
    along its normal; lobes are divided by it so an open lobe has length lobe_size."""
    import numpy as np

    from .. import sh

    z = sh.hemisphere_zonal(bands) if kind == "V" else sh.clamped_cosine_zonal(bands)
    n = np.array([0.0, 0.0, 1.0])
    return float(sh.sh_eval_np(sh.zonal_rotate_np(z, n, bands), n[None], bands)[0])


def lobe_mesh(coeffs, bands: int, center, rot, size: float, norm: float, resolution: int = LOBE_RESOLUTION):
    """Sphere mesh around world point `center` whose radius toward world direction w is
    size * max(0, f(rot @ w)) / norm, f the SH function with camera-space `coeffs`."""
    import numpy as np
    import pyvista as pv

    from ..sh import sh_eval_np

    s = pv.Sphere(radius=1.0, theta_resolution=resolution, phi_resolution=resolution)
    w = np.asarray(s.points, np.float64)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    f = np.maximum(sh_eval_np(coeffs, w @ np.asarray(rot).T, bands), 0.0)
    s.points = np.asarray(center, np.float64) + w * (size * f / norm)[:, None]
    s.point_data["value"] = f
    return s


def frustum_corners(camera, depth: float):
    """(4, 3) world points of the image corners at camera depth `depth`: top-left, top-right,
    bottom-right, bottom-left."""
    import numpy as np

    r, u, f = camera.basis()
    tx, ty = camera.tan_half_fov * camera.aspect, camera.tan_half_fov
    eye = np.asarray(camera.eye, np.float64)
    return np.array([eye + depth * (x * tx * r + y * ty * u + f) for x, y in ((-1, 1), (1, 1), (1, -1), (-1, -1))])


def image_plane_depth(camera) -> float:
    import numpy as np

    return 0.3 * float(np.linalg.norm(np.subtract(camera.target, camera.eye)))


def pixel_on_plane(camera, pixel, depth: float):
    """World point of pixel (i, j)'s centre on the image plane at camera depth `depth`."""
    import numpy as np

    i, j = pixel
    d = camera.pixel_rays()[j, i]
    return np.asarray(camera.eye, np.float64) + depth * (d @ camera.view_rotation())


def overview_camera(camera):
    """pyvista camera position (position, focal point, view up) looking at the frustum and the scene
    from behind, right of and above the render camera; fixed by the camera alone, so images with and
    without any layer line up."""
    import numpy as np

    r, u, f = camera.basis()
    eye = np.asarray(camera.eye, np.float64)
    d = float(np.linalg.norm(np.subtract(camera.target, camera.eye)))
    focal = eye + 0.7 * d * f
    pos = focal + d * (-1.0 * f + 0.75 * r + 0.8 * u)
    return [tuple(pos), tuple(focal), tuple(u)]


def pick_pixel(data: InspectData, point, on_image_plane: bool | None = None) -> tuple[int, int]:
    """The covered pixel a picked world point stands for: on the image plane the covered pixel nearest
    (in the image) to the point's projection, elsewhere the pixel whose G-buffer point is nearest in 3D."""
    import numpy as np

    cam = data.camera
    p = np.asarray(point, np.float64).reshape(3)
    pc = data.rot @ (p - data.eye)
    depth = -pc[2]
    plane = image_plane_depth(cam)
    if on_image_plane is None:
        on_image_plane = depth > 0 and abs(depth - plane) <= 1e-3 * plane
    jj, ii = np.nonzero(data.coverage)
    if len(ii) == 0:
        raise InputError("no geometry is visible from this camera; nothing to inspect")
    if on_image_plane and depth > 0:
        x = pc[0] / depth / (cam.tan_half_fov * cam.aspect)
        y = pc[1] / depth / cam.tan_half_fov
        fi = (x + 1.0) * 0.5 * cam.width - 0.5
        fj = (1.0 - y) * 0.5 * cam.height - 0.5
        k = int(np.argmin((ii - fi) ** 2 + (jj - fj) ** 2))
    else:
        k = int(np.argmin(((data.position[jj, ii] - p) ** 2).sum(axis=1)))
    return int(ii[k]), int(jj[k])


def screen_coords(plotter, points):
    """(N, 2) float (column, row) of world points in the plotter's screenshot (row 0 at the top)."""
    import numpy as np

    ren = plotter.renderer
    h = plotter.window_size[1]
    out = []
    for p in np.asarray(points, np.float64).reshape(-1, 3):
        ren.SetWorldPoint(float(p[0]), float(p[1]), float(p[2]), 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        out.append((x, h - 1 - y))
    return np.array(out)


# ----------------------------------------------------------------------------------------------
# plotter
# ----------------------------------------------------------------------------------------------
def _mesh_polydata(mesh):
    import numpy as np
    import pyvista as pv

    f = np.asarray(mesh.faces, np.int64)
    cells = np.hstack([np.full((len(f), 1), 3, np.int64), f]).ravel()
    return pv.PolyData(np.asarray(mesh.vertices, np.float64), cells)


def _lines(points, pairs):
    import numpy as np
    import pyvista as pv

    cells = np.hstack([[2, a, b] for a, b in pairs])
    return pv.PolyData(np.asarray(points, np.float64), lines=cells)


def _point_cloud(data: InspectData, color: str):
    import math

    import numpy as np
    import pyvista as pv

    cov = data.coverage
    n = int(cov.sum())
    step = max(1, math.ceil(math.sqrt(n / MAX_POINTS))) if n else 1
    sub = np.zeros_like(cov)
    sub[::step, ::step] = True
    sel = cov & sub
    cloud = pv.PolyData(data.position[sel])
    cloud.point_data["rgb"] = data.images[color][sel]
    return cloud


def _image_plane(data: InspectData, color: str):
    import numpy as np
    import pyvista as pv

    c = frustum_corners(data.camera, image_plane_depth(data.camera))
    quad = pv.PolyData(c, np.array([4, 0, 1, 2, 3]))
    # texture (0, 1) is the image's top-left (pv.numpy_to_texture flips row 0 to the top)
    quad.active_texture_coordinates = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    return quad, pv.numpy_to_texture(np.ascontiguousarray(data.images[color]))


def _arrow(start, direction, length: float):
    import numpy as np
    import pyvista as pv

    d = np.asarray(direction, np.float64)
    return pv.Arrow(start=start, direction=d / np.linalg.norm(d), scale=length, shaft_radius=0.02, tip_radius=0.06,
                    tip_length=0.2)


def pixel_layers(data: InspectData, pixel, lobe: str = "V", lobe_scale: float = 1.0):
    """The world-space meshes drawn for one pixel: dict name -> PolyData ("lobe_method", "lobe_gt",
    "normal", "bent_method", "bent_gt", "ray"); lobes missing where a method has no SH."""
    import numpy as np

    i, j = pixel
    p = data.position[j, i]
    size = lobe_size(data, lobe_scale)
    norm = open_value(lobe, data.bands)
    key = "shV" if lobe == "V" else "shT"
    out = {}
    for tag, occ in (("method", data.method), ("gt", data.gt)):
        if occ is None or (tag == "gt" and occ is data.method):
            continue
        coeffs = getattr(occ, key)
        if coeffs is not None:  # the truth is drawn as a wireframe: a coarser sphere keeps it see-through
            res = LOBE_RESOLUTION if tag == "method" or data.method is data.gt else GT_WIRE_RESOLUTION
            out[f"lobe_{tag}"] = lobe_mesh(coeffs[j, i], data.bands, p, data.rot, size, norm, res)
        if occ.bent is not None:
            b = data.to_world_dirs(occ.bent[j, i])
            if np.linalg.norm(b) > 1e-8:
                out[f"bent_{tag}"] = _arrow(p, b, 1.3 * size)
    out["normal"] = _arrow(p, data.normal[j, i], 1.5 * size)
    out["ray"] = _lines(np.stack([data.eye, p]), [(0, 1)])
    return out


def _info_text(data: InspectData, pixels, lobe: str, interactive: bool = False) -> str:
    m = data.method.name
    has_gt = data.gt is not None and data.gt is not data.method
    lines = [f"{data.scene.name}: {m}, {data.settings.samples} samples, {data.bands} bands, R = {data.radius:.3g}"
             + (f", gt {data.settings.gt_rays} rays" if has_gt else "")]
    what = "V" if lobe == "V" else "T = V max(0,n.w)/pi"
    key = "shV" if lobe == "V" else "shT"
    if getattr(data.method, key) is None:
        lines.append(f"lobe {what}: {m} has no SH (lobe from gt only)")
    else:
        lines.append(f"lobe {what}: {m} solid" + (", gt wireframe" if has_gt else ""))
    for px in pixels:
        lines.append(f"pixel {px[0]},{px[1]}: {data.ao_text(px)}")
    if interactive:
        lines.append("left-click a surface or the image plane to inspect that pixel")
    return "\n".join(lines)


def _draw_pixels(plotter, data: InspectData, pixels, lobe, lobe_scale, lobes, gt_lobes, normals, rays, text, state):
    """(Re)draw every per-pixel actor; names are kept in `state` so a new pick replaces them."""
    for name in state.get("names", []):
        plotter.remove_actor(name, reset_camera=False, render=False)
    names = []
    for k, px in enumerate(pixels):
        for layer, mesh in pixel_layers(data, px, lobe, lobe_scale).items():
            if layer.startswith("lobe") and not lobes or layer == "lobe_gt" and not gt_lobes:
                continue
            if layer in ("normal", "bent_method", "bent_gt") and not normals or layer == "ray" and not rays:
                continue
            name = f"px{k}_{layer}"
            kw = dict(name=name, reset_camera=False, pickable=False)
            if layer == "lobe_method":
                plotter.add_mesh(mesh, color=METHOD_COLOR, smooth_shading=True, opacity=0.75, **kw)  # gt shows through
            elif layer == "lobe_gt":
                plotter.add_mesh(mesh, color=GT_COLOR, style="wireframe", line_width=1, **kw)
            elif layer == "normal":
                plotter.add_mesh(mesh, color=NORMAL_COLOR, **kw)
            elif layer == "bent_method":
                plotter.add_mesh(mesh, color=BENT_COLOR if data.method is not data.gt else GT_BENT_COLOR, **kw)
            elif layer == "bent_gt":
                plotter.add_mesh(mesh, color=GT_BENT_COLOR, **kw)
            elif layer == "ray":
                plotter.add_mesh(mesh, color=FRUSTUM_COLOR, line_width=1, opacity=0.6, **kw)
            names.append(name)
    if text:
        plotter.add_text(_info_text(data, pixels, lobe, state.get("interactive", False)), position="upper_left",
                         font_size=9, color="white", name="info")
    state["names"] = names


def build_plotter(data: InspectData, pixels, *, lobe: str = "V", color: str = "ao", window_size=(1280, 800),
                  off_screen: bool | None = True, lobes: bool = True, gt_lobes: bool = True, frustum: bool = True,
                  image_plane: bool = True, points: bool = True, meshes: bool = True, normals: bool = True,
                  rays: bool = True, text: bool = True, legend: bool = True, mesh_opacity: float = 0.35,
                  lobe_scale: float = 1.0, interactive: bool = False):
    """A pyvista Plotter showing `data` in world space with the chosen layers; the camera is
    ``overview_camera(data.camera)`` whatever the layers. `lobes` switches every lobe, `gt_lobes` the
    truth's alone, `rays` the lines from the eye to the inspected points. `interactive` adds left-click
    pixel picking (``plotter._inspect_pick(world_point)`` is what a click does)."""
    import numpy as np
    import pyvista as pv

    if lobe not in ("V", "T"):
        raise ValueError(f"lobe must be 'V' or 'T', got {lobe!r}")
    if color not in ("ao", "shaded"):
        raise ValueError(f"color must be 'ao' or 'shaded', got {color!r}")
    pixels = [tuple(int(v) for v in px) for px in pixels]
    check_pixels(pixels, data.camera, data.coverage)
    pl = pv.Plotter(off_screen=off_screen, window_size=list(window_size))
    pl.set_background(BACKGROUND)
    if meshes:
        for k, m in enumerate(data.scene.meshes):
            if m.n_triangles:
                pl.add_mesh(_mesh_polydata(m), color=tuple(float(c) for c in m.albedo), opacity=mesh_opacity,
                            name=f"mesh{k}_{m.name}", reset_camera=False)
    if points and data.coverage.any():
        pl.add_mesh(_point_cloud(data, color), scalars="rgb", rgb=True, point_size=3, name="gbuffer",
                    reset_camera=False, pickable=False)
    cam = data.camera
    depth = image_plane_depth(cam)
    if frustum:
        c = frustum_corners(cam, depth)
        pts = np.vstack([data.eye[None], c])
        pl.add_mesh(_lines(pts, [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]),
                    color=FRUSTUM_COLOR, line_width=2, name="frustum", reset_camera=False, pickable=False)
    if image_plane:
        quad, tex = _image_plane(data, color)
        pl.add_mesh(quad, texture=tex, name="image_plane", reset_camera=False, lighting=False)
    state: dict = {"interactive": interactive}
    _draw_pixels(pl, data, pixels, lobe, lobe_scale, lobes, gt_lobes, normals, rays, text, state)
    if legend and (lobes or normals):
        m = data.method.name
        entries = []
        key = "shV" if lobe == "V" else "shT"
        if lobes:
            if getattr(data.method, key) is not None and data.method is not data.gt:
                entries.append([f"{m} lobe {lobe}", METHOD_COLOR])
            if data.gt is not None and (gt_lobes or data.gt is data.method):
                entries.append([f"gt lobe {lobe}" + ("" if data.gt is data.method else " (wire)"),
                                METHOD_COLOR if data.gt is data.method else GT_COLOR])
        if normals:
            entries.append(["shading normal", NORMAL_COLOR])
            if data.method.bent is not None and data.method is not data.gt:
                entries.append([f"bent normal {m}", BENT_COLOR])
            if data.gt is not None and data.gt.bent is not None:
                entries.append(["bent normal gt", GT_BENT_COLOR])
        if entries:
            pl.add_legend(entries, bcolor=(0.05, 0.05, 0.05), size=(0.22, 0.04 * len(entries) + 0.02),
                          loc="upper right", face="rectangle")
    pl.camera_position = overview_camera(cam)
    pl.camera.view_angle = 40.0
    pl.reset_camera_clipping_range()

    if interactive:
        def on_pick(point):
            if point is None:
                return
            p = np.asarray(point, np.float64)
            px = pick_pixel(data, p)
            pixels[:] = [px]
            _draw_pixels(pl, data, pixels, lobe, lobe_scale, lobes, gt_lobes, normals, rays, text, state)
            print(f"picked pixel {px[0]},{px[1]}: {data.ao_text(px)}")
            pl.render()

        pl._inspect_pick = on_pick  # what a click does, callable with a world point (also for tests)
        if pl.iren is not None:
            pl.enable_surface_point_picking(callback=on_pick, left_clicking=True, show_point=False, picker="cell",
                                            show_message=False)  # the hint is in the info text
    return pl


def screenshot(plotter, path) -> None:
    """Render off screen and write the PNG atomically (io.write_png goes through io.atomic_output)."""
    from ..io import write_png

    img = plotter.screenshot(return_img=True)
    write_png(path, img[..., :3])


