"""The screen-space one bounce (``--indirect`` for ssdo, sshao and vbao; render/indirect.py): the gather
against its numpy twin, its consistency with the direct pass (Lo = 1 gives 1 - ao), zero where nothing
occludes, colour bleeding where it must, the direct term unchanged, and the outputs."""
from __future__ import annotations

import struct
from dataclasses import replace

import numpy as np
import pytest
import warp as wp
from twins.bounce_numpy import gather_points_np, gather_slices_np

from warp_sshao.cli.main import main
from warp_sshao.io import read_exr
from warp_sshao.render import indirect
from warp_sshao.render.occlusion import METHODS, Frame
from warp_sshao.render.pipeline import camera_light_sh, render, scene_diagonal
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings

CASES = [("sshao", "points"), ("sshao", "horizon"), ("sshao", "bitmask"), ("ssdo", "points"), ("vbao", "bitmask")]


def _sampled(scene, camera, settings):
    """The direct pass of `settings` with its recorded steps, and its frame (no filters)."""
    r = render(scene, settings.with_(indirect="off"), camera, device="cpu")
    frame = Frame(camera=camera, radius=r.radius, light_sh=camera_light_sh(scene.lighting, camera, settings.bands),
                  scene_extent=scene_diagonal(scene), record_steps=True)
    return r, frame, METHODS[settings.method](r.gbuffer, frame, settings)


@pytest.mark.parametrize("method,visibility", CASES[:3])
def test_gather_matches_numpy_twin(method, visibility):
    """figure1 (boxes and a sphere on a floor: back-facing senders too), 32x24, 2 slices: the kernel's
    gather (recorded steps replayed) against the twin's own full walk, on the frame's direct image."""
    scene = load_scene("figure1")
    cam = scene.camera.with_size(32, 24)
    s = Settings(method=method, visibility=visibility, slices=2, deinterleave=False)
    r, frame, occ = _sampled(scene, cam, s)
    e = indirect.gather(r.gbuffer, frame, s, r.rgb, occ).numpy()
    gb = r.gbuffer.numpy()
    planes, direct = r.gbuffer.plane.numpy(), r.rgb.numpy()
    if visibility == "points":
        twin = gather_points_np(gb, planes, direct, cam, r.radius, s)
    else:
        twin = gather_slices_np(gb, planes, direct, cam, r.radius, s, bitmask=visibility == "bitmask",
                                exits=r.gbuffer.exit.numpy()[:, 3])
    assert twin.max() > 0.02  # something bounces
    # float32 against float64: a step on a sector or pixel boundary may fall to the other side (measured
    # here: every pixel within 5e-7, the image sums equal to 1e-6)
    close = np.all(np.abs(e - twin) <= 1e-5 + 1e-4 * np.abs(twin), axis=2)
    assert close.mean() > 0.995, close.mean()
    assert abs(e.sum() / twin.sum() - 1) < 0.005


@pytest.mark.parametrize("method,visibility", CASES)
def test_unit_radiance_gathers_one_minus_ao(method, visibility):
    """Lo = 1 everywhere in a concave corner (every sender faces the receiver): e = 1 - ao of the same
    pass at every pixel, for several words of step bits (2 slices x 12 steps, 40 samples) and the falloff."""
    scene = load_scene("corner")
    cam = scene.camera.with_size(24, 18)
    s = Settings(method=method, visibility=visibility, slices=2, steps=12, samples=40, falloff=0.3, deinterleave=False)
    r, frame, occ = _sampled(scene, cam, s)
    ones = wp.array(np.ones((*r.gbuffer.shape, 3), np.float32), dtype=wp.vec3, device="cpu")
    e = indirect.gather(r.gbuffer, frame, s, ones, occ).numpy()
    cov = r.gbuffer.coverage.numpy() > 0
    one_minus_ao = 1.0 - occ.ao.numpy()
    assert one_minus_ao[cov].mean() > 0.03
    np.testing.assert_allclose(e[..., 0][cov], one_minus_ao[cov], atol=5e-6)
    assert np.all(e[~cov] == 0)


@pytest.mark.parametrize("method,visibility", CASES)
def test_direct_term_unchanged(method, visibility):
    """With the bounce on, the frame's direct part is bit-identical to the frame without it (the
    recording kernels change no arithmetic), rgb is direct + indirect, and the stage is timed."""
    scene = load_scene("corner")
    cam = scene.camera.with_size(24, 18)
    s = Settings(method=method, visibility=visibility)
    for want_sh in (False, True):
        off = render(scene, s, cam, device="cpu", want_sh=want_sh)
        on = render(scene, s.with_(indirect="on"), cam, device="cpu", want_sh=want_sh)
        assert off.direct is None and off.indirect is None and "indirect" not in off.timings
        np.testing.assert_array_equal(on.direct.numpy(), off.rgb.numpy())
        np.testing.assert_array_equal(on.rgb.numpy(), on.direct.numpy() + on.indirect.numpy())
        assert on.indirect.numpy().max() > 0 and on.timings["indirect"] > 0


def _plane_floor(tmp_path, wall: bool):
    text = """
[camera]
eye = [0.0, 1.2, 2.4]
target = [0.0, 0.2, 0.0]
fov_y_deg = 45.0
width = 32
height = 24
[render]
radius = 0.5
[[mesh]]
name = "floor"
shape = "plane"
size = 4.0
subdivisions = 2
albedo = [0.9, 0.9, 0.9]
"""
    if wall:  # a red wall standing on the floor, facing the camera
        text += """
[[mesh]]
name = "wall"
shape = "box"
size = [3.0, 1.0, 0.1]
translate = [0.0, 0.5, -0.4]
albedo = [0.9, 0.05, 0.05]
"""
    text += """
[[light]]
direction = [0.0, 1.0, 0.6]
color = [2.0, 2.0, 2.0]
[sky]
color = [0.1, 0.1, 0.1]
"""
    path = tmp_path / ("wall.toml" if wall else "plane.toml")
    path.write_text(text)
    return load_scene(str(path))


@pytest.mark.parametrize("method,visibility", CASES)
def test_lone_plane_bounces_nothing(tmp_path, method, visibility):
    r = render(_plane_floor(tmp_path, wall=False), Settings(method=method, visibility=visibility, indirect="on"),
               device="cpu")
    assert np.all(r.indirect.numpy() == 0)
    np.testing.assert_array_equal(r.rgb.numpy(), r.direct.numpy())


@pytest.mark.parametrize("method,visibility", CASES)
def test_red_wall_bleeds_onto_the_floor(tmp_path, method, visibility):
    """A white floor in front of a red wall: the floor near the wall's foot gets a red bounce (R well
    above G and B), the floor far in front none; the white floor sends white light back to the wall."""
    scene = _plane_floor(tmp_path, wall=True)
    r = render(scene, Settings(method=method, visibility=visibility, indirect="on"), device="cpu")
    cam = r.camera
    x = r.gbuffer.position.numpy().astype(np.float64) @ cam.view_rotation() + np.asarray(cam.eye)
    prim = r.gbuffer.prim_index.numpy()
    floor = (prim >= 0) & (np.abs(x[..., 1]) < 1e-4)
    ind = r.indirect.numpy()
    near = floor & (x[..., 2] > -0.35) & (x[..., 2] < -0.2)
    far = floor & (x[..., 2] > 0.9)  # beyond R of the wall, and of the blur
    assert near.sum() >= 10 and far.sum() >= 10
    red = ind[near].mean(axis=0)
    assert red[0] > 0.01 and red[0] > 4 * red[1] and red[0] > 4 * red[2], red
    assert np.all(ind[far] == 0)
    wall_foot = (prim >= 0) & (np.abs(x[..., 2] + 0.35) < 1e-3) & (x[..., 1] < 0.2)
    assert wall_foot.sum() >= 3
    assert ind[wall_foot][:, 0].mean() > 0.005  # the wall's foot: the floor's white light times its red


def test_cli_exr_and_png(tmp_path):
    out = tmp_path / "b.exr"
    assert main(["render", "bleed", "--indirect", "--width", "24", "--height", "18", "--out", str(out),
                 "--quiet"]) == 0
    ch, _ = read_exr(out)
    for c in "RGB":
        np.testing.assert_allclose(ch[c], ch[f"direct.{c}"] + ch[f"indirect.{c}"], atol=1e-6)
    assert ch["indirect.R"].max() > ch["indirect.B"].max() > 0  # the orange floor's bounce
    png = tmp_path / "b.png"
    assert main(["render", "bleed", "--method", "vbao", "--indirect", "--width", "24", "--height", "18",
                 "--out", str(png), "--quiet"]) == 0
    assert png.stat().st_size > 0


@pytest.mark.parametrize("method,visibility", CASES[:3])
def test_gather_lanes_equal_one_lane(monkeypatch, method, visibility):
    """The gather's CPU build (16 pixel lanes) against its one-lane build (the CUDA shape), on one
    direct pass: width 37 (a partial lane group), background, several words of step bits (2 slices x
    12 steps, 40 samples) and the falloff. Each lane sums its own marked samples or steps in walk order,
    as the one-lane build does; the lane group's marks say where e can be nonzero."""
    from warp_sshao.runtime import parallel

    scene = load_scene("corner")
    cam = scene.camera.with_size(37, 23)
    s = Settings(method=method, visibility=visibility, slices=2, steps=12, samples=40, falloff=0.3)
    r, frame, occ = _sampled(scene, cam, s)
    out = {}
    for lanes in (16, 1):
        monkeypatch.setattr(parallel, "CPU_LANES", lanes)
        e, groups = indirect.gather_groups(r.gbuffer, frame, s, r.rgb, occ)
        out[lanes] = e.numpy(), groups.numpy()
    e16, g16 = out[16]
    assert e16.max() > 0.02
    # FP contraction may differ between the vector and the scalar build: a sample on a pixel boundary
    # may land on the neighbour (on this AVX2 host: bit-identical)
    close = np.all(np.abs(e16 - out[1][0]) <= 1e-6, axis=2)
    assert close.mean() > 0.99, close.mean()
    assert g16.shape == (23, 3) and out[1][1].shape == (23, 37)
    nonzero = np.any(e16 != 0, axis=2)
    assert np.array_equal(np.repeat(g16, 16, axis=1)[:, :37] | ~nonzero, np.ones_like(nonzero))  # unmarked: e = 0
    assert not np.all(g16)


@pytest.mark.parametrize("lanes", [16, 1])
def test_blur_with_shading_equals_blur_then_add(monkeypatch, lanes):
    """``filtering.deinterleave_indirect`` (the second pass shading, the lanes skipping unmarked groups)
    against ``deinterleave`` then ``add_indirect``: bit-identical, in the CPU and the one-lane build."""
    from warp_sshao.render import filtering
    from warp_sshao.runtime import parallel

    monkeypatch.setattr(parallel, "CPU_LANES", lanes)
    scene = load_scene("figure1")
    cam = scene.camera.with_size(70, 40)
    s = Settings(visibility="bitmask")
    r, frame, occ = _sampled(scene, cam, s)
    e, groups = indirect.gather_groups(r.gbuffer, frame, s, r.rgb, occ)
    ind, rgb = filtering.deinterleave_indirect(e, r.gbuffer, r.radius, r.rgb, groups if lanes > 1 else None)
    ind2, rgb2 = indirect.add_indirect(filtering.deinterleave(e, r.gbuffer, r.radius), r.gbuffer, r.rgb)
    assert ind.numpy().max() > 0.01 and (lanes == 1 or not np.all(groups.numpy()))
    np.testing.assert_array_equal(ind.numpy(), ind2.numpy())
    np.testing.assert_array_equal(rgb.numpy(), rgb2.numpy())


def test_gather_needs_recorded_steps():
    scene = load_scene("corner")
    cam = scene.camera.with_size(8, 6)
    s = Settings()
    r, frame, occ = _sampled(scene, cam, s)
    with pytest.raises(ValueError, match="record"):
        indirect.gather(r.gbuffer, frame, s, r.rgb, replace(occ, steps=None))


def test_compare_shows_with_and_without_the_bounce(tmp_path):
    from warp_sshao.viz.compare import panels_of

    s = Settings(indirect="onscreen", method="gt")
    names = [(n, p.method, p.indirect) for n, p in panels_of(["sshao", "ssao", "gt"], s)]
    assert names == [("sshao", "sshao", "off"), ("sshao + bounce", "sshao", "on"), ("ssao", "ssao", "off"),
                     ("gt + bounce, on-screen senders", "gt", "onscreen")]
    assert [p.indirect for _, p in panels_of(["sshao", "gt"], Settings())] == ["off", "off"]
    out = tmp_path / "c.png"
    assert main(["render", "bleed", "--compare", "sshao,gt", "--indirect", "--onscreen-emitters", "--gt-rays", "4",
                 "--width", "24", "--height", "18", "--out", str(out), "--quiet"]) == 0
    width, height = struct.unpack(">II", out.read_bytes()[16:24])  # the PNG's IHDR
    assert height >= 18 and width >= 4 * 24  # three panels and the close-up
