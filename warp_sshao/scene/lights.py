"""Lighting and its SH projection (world space, linear RGB).

A ``Lighting`` is a sum of distant spherical-cap lights, a constant sky and an optional lat-long
environment map. ``Lighting.sh(bands)`` gives its world-space radiance SH L_k (rotate into camera space
with ``sh.rotate(L, camera.view_rotation())``); ``Lighting.radiance(dirs)`` gives the exact
(not band-limited) radiance for Monte Carlo references.

Distant light convention: ``color`` is the irradiance the light delivers on a surface facing it. The
light is a cap of half-angle alpha of constant radiance L, whose irradiance on a facing surface is
    E = int_cap L cos(theta) dw = L pi sin^2(alpha),   so   L = color / (pi sin^2 alpha).
(For small alpha this is ~ color / Omega with Omega = 2 pi (1 - cos alpha); the two differ by the factor
(1 + cos alpha)/2, 0.998 at the default 5 degrees; we use the exact form so E = color for any alpha.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..sh import _check_bands, cap_zonal, sh_basis_np, zonal_rotate_np

SQRT_4PI = math.sqrt(4.0 * math.pi)
# Linear RGB colours (a light's irradiance, sky radiance, an environment's scale and scaled texels):
# sunlight is ~1e5 lux, and 1e6 keeps every float32 product of shading finite.
MAX_RADIANCE = 1e6
# Smallest cap: 1 - cos(alpha) keeps 8 digits in float64 (a 1e-200 degree cap made 0, a black light);
# the sun is 0.27 degrees.
MIN_ANGULAR_RADIUS_DEG = 0.01


def _vec3(value, what: str) -> tuple[float, float, float]:
    try:
        v = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{what}: expected 3 finite numbers, got {value!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class DistantLight:
    """A distant spherical-cap light. direction: towards the light (normalised here); color: RGB
    irradiance on a surface facing it (see module docstring); angular_radius_deg: cap half-angle."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    angular_radius_deg: float = 5.0

    def __post_init__(self):
        d = np.array(_vec3(self.direction, "light direction"))
        norm = float(np.linalg.norm(d))
        if not norm > 1e-12:
            raise InputError(f"light direction: expected a non-zero vector, got {self.direction!r}")
        c = _vec3(self.color, "light color")
        if not (min(c) >= 0 and max(c) <= MAX_RADIANCE):
            raise InputError(f"light color: expected values in [0, {MAX_RADIANCE:g}], got {self.color!r}")
        try:
            r = float(self.angular_radius_deg)
        except (TypeError, ValueError):
            raise InputError(f"light angular_radius_deg: expected a number, got {self.angular_radius_deg!r}") from None
        if not (MIN_ANGULAR_RADIUS_DEG <= r <= 90.0):
            raise InputError(f"light angular_radius_deg: expected a value in [{MIN_ANGULAR_RADIUS_DEG:g}, 90], "
                             f"got {self.angular_radius_deg!r}")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / norm))
        object.__setattr__(self, "color", c)
        object.__setattr__(self, "angular_radius_deg", r)

    @property
    def half_angle(self) -> float:
        """Cap half-angle alpha in radians."""
        return math.radians(self.angular_radius_deg)

    @property
    def cos_max(self) -> float:
        """cos(alpha): directions w with w . direction >= cos_max lie in the cap (for cone sampling)."""
        return math.cos(self.half_angle)

    @property
    def solid_angle(self) -> float:
        """Omega = 2 pi (1 - cos alpha)."""
        return 2.0 * math.pi * (1.0 - self.cos_max)

    @property
    def radiance(self) -> np.ndarray:
        """(3,) constant radiance inside the cap, color / (pi sin^2 alpha) (irradiance convention)."""
        return np.asarray(self.color) / (math.pi * math.sin(self.half_angle) ** 2)

    def sh(self, bands: int) -> np.ndarray:
        """(bands^2, 3) radiance SH: the cap indicator's zonal coefficients rotated to ``direction``."""
        z = cap_zonal(bands, self.half_angle)[:, None] * self.radiance[None, :]
        return zonal_rotate_np(z, self.direction, bands)


# ----------------------------------------------------------------------------------------------
# Environment map
# ----------------------------------------------------------------------------------------------
def _read_rgb_exr(path: str) -> np.ndarray:
    """(H, W, 3) float64 RGB of an EXR file: R, G, B channels (merged by OpenEXR into 'RGB'/'RGBA'),
    or a single luminance channel 'Y' (replicated)."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch or "RGBA" in ch:
                px = np.asarray(ch["RGB" if "RGB" in ch else "RGBA"].pixels)[..., :3]
            elif "Y" in ch:
                px = np.repeat(np.asarray(ch["Y"].pixels)[..., None], 3, axis=2)
            else:
                raise InputError(
                    f"environment map {path}: expected R, G, B (or Y) channels, found {sorted(ch)}"
                )
    except InputError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError for missing or corrupt files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"environment map {path}: expected a readable OpenEXR file ({msg})") from None
    px = np.asarray(px, np.float64)
    if px.ndim != 3 or px.shape[0] < 1 or px.shape[1] < 1:
        raise InputError(f"environment map {path}: expected a 2D image, got pixel shape {px.shape}")
    if not np.all(np.isfinite(px)):
        raise InputError(f"environment map {path}: expected finite radiance, found NaN or Inf")
    if np.any(px < 0):
        raise InputError(f"environment map {path}: expected radiance >= 0, found negative values")
    return px


@dataclass(frozen=True)
class Environment:
    """A lat-long (equirectangular) HDR radiance map read from an EXR file, times ``scale``.

    Convention (world +Y up): texel (i, j) of a W x H image (column i from the left, row j from the top)
    covers theta in [pi j/H, pi (j+1)/H] measured from +Y and phi in [2 pi i/W, 2 pi (i+1)/W]; its centre
    is theta = pi (j+0.5)/H, phi = 2 pi (i+0.5)/W and
        direction = (sin theta sin phi, cos theta, -sin theta cos phi).
    So row 0 is the zenith (+Y), the centre column (phi = pi) looks down +Z, the column at W/4 down +X,
    at 3W/4 down -X, and the left/right edges down -Z; seen from inside (a viewer facing +Z with +Y up
    has -X on the right) the image is not mirrored. Inverse: theta = acos(y), phi = atan2(x, -z) mod 2 pi.
    """

    path: str
    scale: float = 1.0
    _rgb: np.ndarray = field(init=False, repr=False, compare=False)
    _sh_cache: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self):
        try:
            s = float(self.scale)
        except (TypeError, ValueError):
            s = float("nan")
        if not (0 <= s <= MAX_RADIANCE):
            raise InputError(f"environment scale: expected a number in [0, {MAX_RADIANCE:g}], got {self.scale!r}")
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "path", str(self.path))
        rgb = _read_rgb_exr(self.path)
        peak = float(rgb.max()) * s
        if peak > MAX_RADIANCE:
            raise InputError(f"environment map {self.path}: radiance reaches {peak:.3g} after scale {s:g}; expected "
                             f"at most {MAX_RADIANCE:g} (lower the scale)")
        object.__setattr__(self, "_rgb", rgb * s)

    @property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) float64 scaled radiance (read-only view)."""
        v = self._rgb.view()
        v.flags.writeable = False
        return v

    def texel_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """((H, W, 3) texel-centre directions, (H,) solid angle of one texel of each row).

        Row j spans the band cos theta in [cos theta_1, cos theta_0]; its texels have the exact solid
        angle (2 pi / W)(cos theta_0 - cos theta_1), so the weights sum to 4 pi exactly."""
        h, w = self._rgb.shape[:2]
        theta = np.pi * (np.arange(h) + 0.5) / h
        phi = 2 * np.pi * (np.arange(w) + 0.5) / w
        st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
        d = np.stack(
            np.broadcast_arrays(st * np.sin(phi)[None], ct, -st * np.cos(phi)[None]), axis=-1
        )
        edges = np.cos(np.pi * np.arange(h + 1) / h)
        return d, (2 * np.pi / w) * (edges[:-1] - edges[1:])

    def lookup(self, dirs) -> np.ndarray:
        """(N, 3) radiance of the texel containing each unit direction (nearest texel, i.e. the
        piecewise-constant function that ``project`` integrates)."""
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        h, w = self._rgb.shape[:2]
        theta = np.arccos(np.clip(d[:, 1], -1.0, 1.0))
        phi = np.mod(np.arctan2(d[:, 0], -d[:, 2]), 2 * np.pi)
        j = np.clip((theta * (h / np.pi)).astype(np.int64), 0, h - 1)
        i = np.clip((phi * (w / (2 * np.pi))).astype(np.int64), 0, w - 1)
        return self._rgb[j, i]

    def project(self, bands: int) -> np.ndarray:
        """(bands^2, 3) radiance SH by quadrature over texel centres with exact per-row solid-angle
        weights: L_k = sum_texels Omega_row L_texel Y_k(centre). Processed in row chunks to bound memory;
        cached per bands."""
        bands = _check_bands(bands)
        if bands not in self._sh_cache:
            d, omega = self.texel_directions()
            h, w = d.shape[:2]
            out = np.zeros((bands * bands, 3))
            rows = max(1, (1 << 18) // w)
            for j0 in range(0, h, rows):
                j1 = min(h, j0 + rows)
                y = sh_basis_np(d[j0:j1].reshape(-1, 3), bands)
                wl = (self._rgb[j0:j1] * omega[j0:j1, None, None]).reshape(-1, 3)
                out += y.T @ wl
            self._sh_cache[bands] = out
        return self._sh_cache[bands].copy()

    def average(self) -> np.ndarray:
        """(3,) mean radiance over the sphere (exact for the piecewise-constant map)."""
        _, omega = self.texel_directions()
        return np.einsum("hwc,h->c", self._rgb, omega) / (4 * np.pi)


# ----------------------------------------------------------------------------------------------
# Lighting
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Lighting:
    """Sum of distant cap lights, a uniform sky of constant radiance ``sky`` and an optional environment."""

    lights: tuple[DistantLight, ...] = ()
    sky: tuple[float, float, float] = (0.0, 0.0, 0.0)
    environment: Environment | None = None
    # SH per band count: every frame needs them (an environment's projection is a full quadrature)
    _sh: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        lights = tuple(self.lights)
        for l in lights:
            if not isinstance(l, DistantLight):
                raise InputError(f"lighting: expected DistantLight entries, got {type(l).__name__}")
        sky = _vec3(self.sky, "sky radiance")
        if not (min(sky) >= 0 and max(sky) <= MAX_RADIANCE):
            raise InputError(f"sky radiance: expected values in [0, {MAX_RADIANCE:g}], got {self.sky!r}")
        if self.environment is not None and not isinstance(self.environment, Environment):
            raise InputError(f"lighting: expected an Environment, got {type(self.environment).__name__}")
        object.__setattr__(self, "lights", lights)
        object.__setattr__(self, "sky", sky)

    def sh(self, bands: int) -> np.ndarray:
        """(bands^2, 3) world-space radiance SH: caps analytically (cap_zonal rotated to each light),
        sky only in L_0 = c sqrt(4 pi) (= int c Y_0), environment by texel quadrature."""
        bands = _check_bands(bands)
        if bands not in self._sh:
            out = np.zeros((bands * bands, 3))
            for l in self.lights:
                out += l.sh(bands)
            out[0] += np.asarray(self.sky) * SQRT_4PI
            if self.environment is not None:
                out += self.environment.project(bands)
            self._sh[bands] = out
        return self._sh[bands].copy()

    def radiance(self, dirs) -> np.ndarray:
        """(N, 3) exact radiance at unit world directions: cap indicators (w . d >= cos alpha) of
        constant radiance, plus sky, plus the environment's texel."""
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        out = np.broadcast_to(np.asarray(self.sky), d.shape).copy()
        for l in self.lights:
            inside = d @ np.asarray(l.direction) >= l.cos_max
            out += inside[:, None] * l.radiance[None, :]
        if self.environment is not None:
            out += self.environment.lookup(d)
        return out

    def background(self, dirs) -> np.ndarray:
        """(N, 3) radiance seen past the geometry in unit world directions: the sky plus the
        environment's texel (the distant lights' small discs are left out of a picture's background)."""
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        out = np.broadcast_to(np.asarray(self.sky), d.shape).copy()
        if self.environment is not None:
            out += self.environment.lookup(d)
        return out

    def average(self) -> np.ndarray:
        """(3,) mean radiance over the sphere, (1/4 pi) int L dw."""
        out = np.asarray(self.sky, np.float64).copy()
        for l in self.lights:
            out += l.radiance * l.solid_angle / (4 * np.pi)
        if self.environment is not None:
            out += self.environment.average()
        return out


__all__ = ["DistantLight", "Environment", "Lighting"]
