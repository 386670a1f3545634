"""Tests of warp_sshao.scene.lights: cap lights, sky, environment maps and their SH."""
import math

import numpy as np
import OpenEXR
import pytest

from warp_sshao import sh
from warp_sshao.errors import InputError
from warp_sshao.sampling import square_to_uniform_cone_np, tangent_frame_np
from warp_sshao.scene.lights import DistantLight, Environment, Lighting

M0 = [0, 2, 6, 12]


def axis_grid(axis, splits, n_t=24, n_phi=48):
    """Gauss-Legendre in t = w . axis on each interval [splits[i], splits[i+1]] x uniform phi about
    ``axis``: exact for band-limited integrands that are smooth on each interval."""
    x, w = np.polynomial.legendre.leggauss(n_t)
    dirs, weights = [], []
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    frame = tangent_frame_np(np.asarray(axis, float) / np.linalg.norm(axis))
    for t0, t1 in zip(splits[:-1], splits[1:]):
        t = 0.5 * (t1 - t0) * x + 0.5 * (t1 + t0)
        tt, pp = np.meshgrid(t, phi, indexing="ij")
        s = np.sqrt(1 - tt**2)
        d = np.stack([s * np.cos(pp), s * np.sin(pp), tt], -1).reshape(-1, 3)
        dirs.append(d @ frame.T)
        weights.append(np.repeat(0.5 * (t1 - t0) * w, n_phi) * (2 * np.pi / n_phi))
    return np.concatenate(dirs), np.concatenate(weights)


def fibonacci(n):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (3 - math.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def write_exr(path, rgb, interleaved=False):
    rgb = np.ascontiguousarray(rgb, np.float32)
    chans = {"RGB": rgb} if interleaved else {c: np.ascontiguousarray(rgb[..., k]) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, chans).write(str(path))
    return str(path)


# --- DistantLight ---------------------------------------------------------------------------------
def test_light_normalised_and_validated():
    l = DistantLight((0, 2, 0), (1, 2, 3), 10)
    assert l.direction == (0.0, 1.0, 0.0) and l.color == (1.0, 2.0, 3.0)
    assert l.solid_angle == pytest.approx(2 * math.pi * (1 - math.cos(math.radians(10))))
    for kwargs in [dict(direction=(0, 0, 0)), dict(direction=(np.nan, 0, 1)), dict(direction=(1, 0)),
                   dict(direction=(0, 1, 0), color=(1, -1, 0)), dict(direction=(0, 1, 0), color=(1, np.inf, 0)),
                   dict(direction=(0, 1, 0), angular_radius_deg=0), dict(direction=(0, 1, 0), angular_radius_deg=91)]:
        with pytest.raises(InputError):
            DistantLight(**kwargs)


@pytest.mark.parametrize("radius_deg", [5.0, 30.0, 90.0])
def test_light_irradiance_convention(radius_deg):
    # int over the hemisphere facing the light of radiance * cos = color (split at the cap edge).
    d = np.array([0.3, 0.8, -0.5])
    light = DistantLight(d, (0.5, 1.0, 2.0), radius_deg)
    lighting = Lighting((light,))
    c = light.cos_max
    dirs, w = axis_grid(d, [0.0, c, 1.0] if c > 0 else [0.0, 1.0])
    e = (lighting.radiance(dirs) * (dirs @ light.direction)[:, None] * w[:, None]).sum(0)
    np.testing.assert_allclose(e, light.color, rtol=1e-10)
    # Same with cone sampling (the renderers' estimator): mean of L cos / pdf.
    u = np.random.default_rng(0).random((20000, 2))
    local = square_to_uniform_cone_np(u, c)
    world = local @ tangent_frame_np(np.array(light.direction)).T
    pdf = 1 / light.solid_angle
    est = (lighting.radiance(world) * local[:, 2:3] / pdf).mean(0)
    np.testing.assert_allclose(est, light.color, rtol=1e-2)


@pytest.mark.parametrize("radius_deg", [5.0, 20.0, 90.0])
def test_cap_sh_matches_projection(radius_deg):
    light = DistantLight((-0.2, 0.5, 0.9), (1.0, 0.5, 0.25), radius_deg)
    lighting = Lighting((light,))
    c = light.cos_max
    dirs, w = axis_grid(light.direction, [-1.0, c, 1.0])
    proj = sh.sh_project_np(lighting.radiance(dirs), dirs, w, 4)
    np.testing.assert_allclose(lighting.sh(4), proj, atol=1e-10 * np.abs(proj).max())
    # Average radiance over the sphere.
    mean = (lighting.radiance(dirs) * w[:, None]).sum(0) / (4 * np.pi)
    np.testing.assert_allclose(lighting.average(), mean, rtol=1e-10)


def test_sky():
    lighting = Lighting(sky=(0.2, 0.4, 0.8))
    L = lighting.sh(4)
    np.testing.assert_allclose(L[0], np.array([0.2, 0.4, 0.8]) * math.sqrt(4 * math.pi), rtol=1e-14)
    assert np.all(L[1:] == 0)
    np.testing.assert_allclose(lighting.radiance(fibonacci(10)), np.tile([0.2, 0.4, 0.8], (10, 1)))
    np.testing.assert_allclose(lighting.average(), [0.2, 0.4, 0.8])
    with pytest.raises(InputError):
        Lighting(sky=(-1, 0, 0))


def test_rotated_lighting_is_camera_space():
    # sh.rotate(L, V) is the SH of the camera-space lighting w_cam -> L(V^T w_cam).
    lighting = Lighting((DistantLight((0.1, 1, 0.2), (1, 1, 1), 40),), sky=(0.1, 0.1, 0.1))
    V = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # a camera looking down world +X
    Lc = sh.rotate(lighting.sh(3), V)
    Lw = lighting.sh(3)
    w = fibonacci(50)
    np.testing.assert_allclose(sh.sh_eval_np(Lc, w @ V.T, 3), sh.sh_eval_np(Lw, w, 3), atol=1e-12)


# --- Environment ----------------------------------------------------------------------------------
def test_env_constant_equals_sky(tmp_path):
    c = np.array([0.5, 1.0, 2.0])
    path = write_exr(tmp_path / "const.exr", np.broadcast_to(c, (32, 64, 3)))
    env = Environment(path, scale=2.0)
    L = Lighting(environment=env).sh(4)
    ref = Lighting(sky=tuple(2 * c)).sh(4)
    np.testing.assert_allclose(L[0], ref[0], rtol=1e-12)  # exact solid-angle weights sum to 4 pi
    np.testing.assert_allclose(L[1:], 0.0, atol=1e-3 * ref[0].max())  # midpoint rule in theta
    np.testing.assert_allclose(env.average(), 2 * c, rtol=1e-12)


def test_env_orientation(tmp_path):
    h, w = 8, 16
    jj, ii = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rgb = np.stack([ii, jj, np.zeros_like(ii)], -1).astype(np.float32)  # R = column, G = row
    env = Environment(write_exr(tmp_path / "ij.exr", rgb, interleaved=True))
    # Texel centres look up their own texel (forward and inverse maps agree).
    d, omega = env.texel_directions()
    np.testing.assert_array_equal(env.lookup(d.reshape(-1, 3)), rgb.reshape(-1, 3))
    assert omega.sum() * w == pytest.approx(4 * math.pi, rel=1e-14)
    # Documented directions: +Y -> row 0; just above the horizon +Z -> centre column, +X -> W/4,
    # -X -> 3W/4, -Z -> column 0.
    e = 1e-3
    probe = np.array([[0, 1, 0], [0, e, 1], [1, e, 0], [-1, e, 0], [e, e, -1]], float)
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    got = env.lookup(probe)
    assert got[0, 1] == 0
    np.testing.assert_array_equal(got[1:, 0], [w // 2, w // 4, 3 * w // 4, 0])
    np.testing.assert_array_equal(got[1:, 1], h // 2 - 1)


def test_env_projection_matches_dense_qmc(tmp_path):
    h, w = 32, 64
    env0 = Environment(write_exr(tmp_path / "one.exr", np.ones((h, w, 3))))
    d, _ = env0.texel_directions()
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    rgb = np.stack([1 + 0.5 * x + 0.3 * y**2, np.exp(2 * y), (z > 0.3) * 2.0 + 0.1], -1)
    env = Environment(write_exr(tmp_path / "smooth.exr", rgb))
    lighting = Lighting(environment=env)
    q = fibonacci(1_000_000)
    ref = sh.sh_project_np(lighting.radiance(q), q, np.full(len(q), 4 * np.pi / len(q)), 4)
    np.testing.assert_allclose(lighting.sh(4), ref, atol=5e-3 * np.abs(ref).max())
    np.testing.assert_allclose(lighting.average(), lighting.radiance(q).mean(0), rtol=2e-3)


def test_env_errors(tmp_path):
    with pytest.raises(InputError, match="missing.exr"):
        Environment(str(tmp_path / "missing.exr"))
    bad = tmp_path / "corrupt.exr"
    bad.write_bytes(b"not an exr at all")
    with pytest.raises(InputError, match="corrupt.exr"):
        Environment(str(bad))
    zonly = tmp_path / "z.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Z": np.ones((4, 8), np.float32)}).write(str(zonly))
    with pytest.raises(InputError, match="channels"):
        Environment(str(zonly))
    nan = np.ones((4, 8, 3), np.float32)
    nan[1, 2, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        Environment(write_exr(tmp_path / "nan.exr", nan))
    with pytest.raises(InputError):
        Environment(write_exr(tmp_path / "ok.exr", np.ones((4, 8, 3))), scale=-1)
