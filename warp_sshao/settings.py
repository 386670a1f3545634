"""User settings: one frozen dataclass, validated once (XeGTAO style).

Each field documents its meaning, range, default and effect on cost. Kernels never see these;
they get the derived ``OcclusionParams`` struct from ``occlusion.common.derive_params``.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields, replace

from .errors import InputError

DISTANCES = ("volume", "sphere")
VISIBILITIES = ("points", "horizon", "bitmask")
# One bounce of indirect light (docs/method.md, "Indirect light"): off; on; onscreen = the ray-traced
# truth with only the senders the camera sees (the best any screen-space bounce can do).
INDIRECTS = ("off", "on", "onscreen")
INDIRECT_METHODS = ("ssdo", "sshao", "vbao", "gt", "reference")  # the methods with a bounce
RAY_TRACED = ("gt", "reference")
AO_METHODS = ("ssao", "gtao", "vbao")  # estimate ao alone, shaded as ao x the unshadowed SH irradiance
# The one list of method names (``--method``, scene files, validation), each with its one-line
# description; ``render.occlusion.METHODS`` implements every name but "gbuffer" and checks that it does.
METHODS = {
    "gbuffer": "the G-buffer only (shading normals as colours)",
    "ssao": "screen-space AO, shaded with the SH lighting",
    "sshao": "screen-space SH occlusion (SSSHO; --visibility points is the paper's estimator)",
    "ssdo": "screen-space directional occlusion",
    "gtao": "horizon-based AO (GTAO), shaded like ssao",
    "vbao": "visibility-bitmask AO, shaded like ssao",
    "gt": "ray-traced SH truth",
    "reference": "ray-traced, lighting not band-limited",
}
# the string settings' allowed values
CHOICES = {"method": tuple(METHODS), "distances": DISTANCES, "visibility": VISIBILITIES, "indirect": INDIRECTS}
MAX_RADIUS = 1e30  # finite radii stay far inside float32
# The largest image width or height anywhere (cameras, --width/--height of every command): pixel
# indices and per-pixel seeds stay far inside int32; whether an image fits in memory is the memory
# guard's call (cli.options.check_memory), not this limit's.
MAX_SIDE = 16384
# The study's estimators (``validate --methods``, the tuning table): a screen-space method and, for
# sshao, its visibility; ssao and ssdo sample points, gtao walks horizons, vbao sets a bitmask.
ESTIMATORS = {"ssao": ("ssao", "points"), "ssdo": ("ssdo", "points"), "sshao": ("sshao", "points"),
              "sshao_horizon": ("sshao", "horizon"), "sshao_bitmask": ("sshao", "bitmask"),
              "gtao": ("gtao", "horizon"), "vbao": ("vbao", "bitmask")}
SLICE_WALKS = ("sshao_horizon", "sshao_bitmask", "gtao", "vbao")  # their budget: slices x steps, not samples
# Defaults that depend on the estimator: the values `validate --tune` chose on training views and
# checked on held-out ones (study.tune; docs/study.md, "Held-out tuning"). A field left unset (None)
# takes its estimator's value, else the shared one under None; a value given is never replaced.
ESTIMATOR_DEFAULTS = {
    None: {"slices": 1, "steps": 8, "thickness": "0.3R", "lowpass_sigma_deg": 4.0},
    "sshao_horizon": {"slices": 2, "steps": 4},
    "sshao_bitmask": {"lowpass_sigma_deg": 0.0},
}
PER_ESTIMATOR = tuple(ESTIMATOR_DEFAULTS[None])


def estimator_of(method: str, visibility: str) -> str:
    """The study's name of `method` with `visibility` (a key of ESTIMATORS for the screen-space ones)."""
    return method if method != "sshao" or visibility == "points" else f"sshao_{visibility}"


def walks_slices(settings) -> bool:
    """Whether `settings` run a slice walk (SLICE_WALKS), whose budget is slices x steps, not samples."""
    return estimator_of(settings.method, settings.visibility) in SLICE_WALKS


def budget_text(settings) -> str:
    """The per-pixel budget in words: "1 x 8 slices x steps" or "16 samples"."""
    return (f"{settings.slices} x {settings.steps} slices x steps" if walks_slices(settings)
            else f"{settings.samples} samples")


def default_text(name: str) -> str:
    """A PER_ESTIMATOR field's defaults in words (``--help``, docs/settings.md), e.g. "sshao_horizon 2, else 1"."""
    own = [f"{est} {d[name]:g}" if isinstance(d[name], float) else f"{est} {d[name]}"
           for est, d in ESTIMATOR_DEFAULTS.items() if est is not None and name in d]
    shared = ESTIMATOR_DEFAULTS[None][name]
    return ", ".join(own + [("else " if own else "") + (f"{shared:g}" if isinstance(shared, float) else str(shared))])


def estimator_defaults(method: str, visibility: str) -> dict:
    """The PER_ESTIMATOR fields' defaults of `method` with `visibility`."""
    return {**ESTIMATOR_DEFAULTS[None], **ESTIMATOR_DEFAULTS.get(estimator_of(method, visibility), {})}


# Temporal accumulation (render --temporal, render.temporal): frames blended with weight 1/N.
DEFAULT_HISTORY = 4
MAX_HISTORY = 256


@dataclass(frozen=True)
class Settings:
    method: str = "sshao"
    """Which image to make: gbuffer, ssao, sshao (SSSHO; the paper's estimator with visibility
    "points"), ssdo, gtao (horizon-based AO), vbao
    (visibility-bitmask AO), gt (ray-traced SH truth) or reference (ray-traced, lighting not
    band-limited)."""
    visibility: str = "bitmask"
    """SSSHO's visibility estimate: "bitmask" (32 sectors per slice set between each sample's front and
    back, the visibility bitmask's; the back from the exit layer, ``exit_layer``), "horizon" (per
    slice, everything below the highest sample is occluded, GTAO's) or "points" (the paper: N point
    samples in the hemisphere's volume, occluded where the G-buffer is closer); the visible arcs are
    projected into shV and shT exactly. Bitmask by default: AO PSNR against the ray-traced truth
    (320x240, R = 0.5, defaults, filters on) corner / spheres / thin / stairs / terrain 35.1 / 31.8 /
    30.1 / 33.0 / 36.5 dB against the points' 26.7 / 22.2 / 18.1 / 22.9 / 30.7 (horizon, 2 x 4: 32.8 /
    26.1 / 24.2 / 30.1 / 33.9), and on figure1 the shaded RMSE 0.28x SSAO's (horizon 0.53x, points
    0.90x). Cost: points ~N depth fetches (sampling kernel 1.10-1.18x SSAO's at 16; figure1
    1280x720, AVX2, ten bench runs); horizon and bitmask 2 x slices x steps fetches (``steps``; at
    the defaults horizon 1.47-1.59x, bitmask 1.77-1.87x), the bitmask one raster pass more (the exit
    layer)."""
    samples: int = 16
    """Screen-space samples per pixel, N >= 1 (1..4096). Cost: linear in N for ssao/sshao/ssdo."""
    bands: int = 3
    """SH bands L, 1..4 (L^2 coefficients). 1 reduces SSSHO to AO. Cost: small; shT/shV storage L^2."""
    radius: float | None = None
    """Occlusion radius R in world units, > 0 or inf. None: the scene file's value, else 10% of the
    scene's bounding-box diagonal. Shared by every method and the ray-traced truth. Cost: larger R
    touches more of the G-buffer (cache misses), no extra samples."""
    seed: int = 0
    """Seed of the interleaved pattern and the ground-truth rays, >= 0. Same seed: bit-identical output."""
    distances: str = "volume"
    """Where along each direction the sample point lies: "volume" (the paper: uniform in the
    hemisphere's volume, r = R u^(1/3)) or "sphere" (on the sphere of radius R, r = R). "sphere" tests
    the far end of the occlusion ray, which for a single occluding surface is exactly the ray test that
    defines V, but misses occluders thinner than R that the sample passes through; "volume" catches
    those and adds a distance falloff. Measured against the ray-traced truth (160x120, 16 samples,
    filters on, ao RMSE volume / sphere): figure1 0.110 / 0.132, spheres 0.080 / 0.094, corner
    0.050 / 0.041; so the paper's "volume" stays the default. Cost: 0."""
    range_check: bool = True
    """Ignore occluders more than R closer to the camera than the shaded point (a screen-space sample
    can land on a distant foreground object that does not really occlude). Off: dark halos around
    foreground silhouettes. Cost: ~0."""
    interleave: bool = True
    """4x4 interleaved pattern: each pixel of a 4x4 block takes its own set of N directions (16N
    directions per block). Off: every pixel uses set 0 (structured but noise-free banding). Cost: 0."""
    deinterleave: bool = True
    """Geometry-aware 4x4 blur that merges the 16 sets (paper step 3). Cost: a 5-tap horizontal and a
    5-tap vertical pass (ends at half weight: centred)."""
    lowpass_sigma_deg: float | None = None
    """Angular std. dev. (degrees, 0..90) of sshao's SH-domain Gaussian low-pass; 0 switches it off.
    Band l is scaled by exp(-l(l+1) sigma^2 / 2). Default per estimator, from the held-out tuning
    (docs/study.md): 4 deg for the point and horizon visibilities (held-out shaded RMSE, 8 deg -> 4:
    points 0.02292 -> 0.02228), 0 for the bitmask, whose blurred visibility the low-pass only widens
    (0.01188 at 8 deg -> 0.01007 at 0; figure1 320x240 0.00966 -> 0.00928). A sweep of the points
    (figure1, corner, spheres; 4 and 16 samples; 2-4 bands; blur on), shaded RMSE relative to no
    low-pass, mean (worst): 4 deg 0.990 (1.007), 8 deg 0.988 (1.122), 12 deg 1.059 (1.532), 18 deg
    1.379 (2.904). Cost: none (folded into the blur's last pass or the lighting vector)."""
    slices: int | None = None
    """Slices per pixel of gtao, vbao and sshao with horizon or bitmask visibility, 1..64; the 4x4
    interleave rotates them per pixel (16 x slices directions per block, merged by the blur). Default
    per estimator (held-out tuning, docs/study.md): 2 for sshao horizon (2 x 4: held-out shaded RMSE
    0.01791 at 1 x 8 -> 0.01656, while its AO PSNR falls, five-scene mean 30.55 -> 29.39 dB), else 1:
    at equal fetches steps before slices (sshao bitmask, mean AO PSNR against the ray-traced truth of
    five scenes, 320x240, R = 0.5: 32 fetches 1 x 16 34.83 dB, 2 x 8 34.50; 64 fetches 2 x 16 36.56),
    and a slice costs more than 8 steps (its setup and SH projection: 2 x 8 3.26x SSAO-16's kernel,
    1 x 16 3.08x). Cost: linear."""
    steps: int | None = None
    """Depth fetches per slice and side (gtao, vbao, horizon/bitmask sshao), 1..256, evenly spread out
    to the screen extent of R, jittered per pattern set. Default per estimator: 4 for sshao horizon,
    else 8; the defaults (1 x 8 or 2 x 4, x 2 sides) fetch as often as SSAO's 16 samples: sshao
    bitmask five-scene mean AO PSNR (320x240, R = 0.5, exit layer, 0.3R) 1 x 2 23.29, 1 x 3 26.19,
    1 x 4 28.59, 1 x 8 33.30, 1 x 16 34.83 dB (ssao-16 24.13). Cost: linear, ~0.15x SSAO-16's
    sampling kernel per step (both sides) plus ~0.55x per pixel and slice (sshao bitmask, figure1
    1280x720, 2 threads, AVX2, one process: 1 x 1 0.72x, 1 x 2 0.87-0.89x, 1 x 4 1.20-1.32x, 1 x 8
    1.85-1.88x, 1 x 16 3.08x)."""
    thickness: float | str | None = None
    """Occluder thickness of the bitmask (vbao, sshao --visibility bitmask) where the exit layer has
    none or less (open surfaces, planes, thin boards): a sample occludes the sectors between its
    surface point and that point pushed back along its pixel ray by this much in depth. World units (> 0), or
    a multiple of R written "<k>R" (e.g. "0.3R"). It also bridges the gaps between a slice's steps.
    With the exit layer, AO PSNR (sshao bitmask 1 x 8, five-scene mean, 320x240, R = 0.5) 0.2R /
    0.25R / 0.3R / 0.35R / 0.4R / 0.5R: 32.29 / 33.03 / 33.30 / 33.30 / 33.14 / 32.68 dB; 0.3R has
    the best worst scene (thin 30.11; 0.35R 29.68), and the held-out tuning keeps it (0.2R, 0.3R, 0.5R,
    1R for sshao bitmask and vbao). Held out: figure1 26.84, bunny 34.84 (0.5R
    without the exit layer: 24.94, 30.85). gtao: an occluder the exit layer shows thinner than this
    is thin, and its samples get XeGTAO's thin-occluder compensation (``horizon.THIN_COMPENSATION``;
    AO PSNR at 0.15R / 0.3R / 0.5R: thin 27.61 / 27.62 / 27.61, spheres 26.96 / 26.79 / 26.11 dB;
    without it 24.42, 26.99). Cost: 0."""
    exit_layer: bool = True
    """Bitmask occluders (vbao, sshao --visibility bitmask) as thick as they are: where a sample lands
    on a closed surface seen from outside, its sectors run from the visible point to where its pixel
    ray leaves that surface (the exit layer: a second raster pass of the faces turned away from the
    camera, ``raster.exit_layer``), or ``thickness`` if that is more. Needs meshes wound
    counter-clockwise seen from outside. AO PSNR on (off, 0.5R): spheres 31.8 (25.8), thin 30.1
    (27.4), five-scene mean 33.30 (31.45) dB; figure1 shaded RMSE 0.29x SSAO's (0.54x). gtao: the
    thin-occluder test (``thickness``); off, plain GTAO: thin 24.42 dB (on: 27.62). Cost: one more
    raster pass of the scene (about the first pass's time); the exit depth shares the plane's row."""
    falloff: float = 0.0
    """Horizon falloff (gtao, sshao --visibility horizon) as a fraction of R, 0..1: samples farther than
    (1 - falloff) R raise the horizon less, to nothing at R (XeGTAO's falloff, its default 0.615);
    0 is the hard cut at R that the ray-traced truth uses. Cost: 0."""
    gt_rays: int = 256
    """Rays per pixel of the ray-traced truth (1..65536), stratified. Cost: linear."""
    indirect: str = "off"
    """One bounce of indirect light (ssdo, sshao, vbao, gt, reference): "off", "on" (light leaving the
    surfaces within R, their albedo times their own direct light, gathered with the receiver's cosine)
    or "onscreen" (gt and reference only: only senders the camera sees count, the best a screen-space
    bounce can do). R,G,B are then direct + indirect; the EXR adds direct.* and indirect.*. Screen
    space: the direct pass marks its occluded samples or slice steps, and they are replayed on its
    direct image (sender radiance), blurred, times the albedo; indirect RMSE against the on-screen
    truth 0.20-0.37x that of leaving it out (sshao bitmask, nine scenes, 160x120). Cost: the frame
    1.29-1.37x (points) / 1.29-1.47x (bitmask) the frame without (bench, figure1 1280x720, AVX2, 2
    threads, three runs)."""

    def __post_init__(self):
        unset = frozenset(n for n in PER_ESTIMATOR if getattr(self, n) is None)
        object.__setattr__(self, "_unset", unset)  # not a field: equal settings compare equal
        for name, v in estimator_defaults(self.method, self.visibility).items():
            if name in unset:
                object.__setattr__(self, name, v)
        validate(self)

    def with_(self, **changes) -> "Settings":
        """A copy with `changes`; the fields that took their estimator's default take the new
        estimator's (``with_(method="gtao")`` is ``Settings(method="gtao", ...)``)."""
        return replace(self, **{n: None for n in self._unset if n not in changes}, **changes)


FIELD_NAMES = tuple(f.name for f in fields(Settings))


def _int(s, name, lo, hi):
    v = getattr(s, name)
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        else:
            raise InputError(f"setting '{name}': expected a whole number in [{lo}, {hi}], got {v!r}")
    if not lo <= v <= hi:
        raise InputError(f"setting '{name}': expected a whole number in [{lo}, {hi}], got {v}")
    object.__setattr__(s, name, v)


def validate(s: Settings) -> None:
    if s.method not in METHODS:
        raise InputError(f"setting 'method': expected one of {', '.join(METHODS)}, got {s.method!r}")
    _int(s, "samples", 1, 4096)
    _int(s, "bands", 1, 4)
    _int(s, "seed", 0, 2**31 - 1)
    _int(s, "gt_rays", 1, 65536)
    _int(s, "slices", 1, 64)
    _int(s, "steps", 1, 256)
    if s.visibility not in VISIBILITIES:
        raise InputError(f"setting 'visibility': expected one of {', '.join(VISIBILITIES)}, got {s.visibility!r}")
    object.__setattr__(s, "thickness", _thickness(s.thickness))
    try:
        fo = float(s.falloff)
    except (TypeError, ValueError):
        fo = float("nan")
    if not 0.0 <= fo <= 1.0:
        raise InputError(f"setting 'falloff': expected a fraction of R in [0, 1], got {s.falloff!r}")
    object.__setattr__(s, "falloff", fo)
    if s.radius is not None:
        try:
            r = float(s.radius)
        except (TypeError, ValueError):
            raise InputError(f"setting 'radius': expected a number > 0 or 'inf', got {s.radius!r}") from None
        if not (r > 0.0) or math.isnan(r):
            raise InputError(f"setting 'radius': expected a number > 0 or 'inf', got {s.radius!r}")
        if MAX_RADIUS < r < math.inf:  # beyond float32 range it would silently become inf in the kernels
            raise InputError(f"setting 'radius': expected at most {MAX_RADIUS:g} or 'inf' (no limit), got {s.radius!r}")
        object.__setattr__(s, "radius", r)
    if s.distances not in DISTANCES:
        raise InputError(f"setting 'distances': expected one of {', '.join(DISTANCES)}, got {s.distances!r}")
    for name in ("range_check", "interleave", "deinterleave", "exit_layer"):
        if not isinstance(getattr(s, name), bool):
            raise InputError(f"setting '{name}': expected true or false, got {getattr(s, name)!r}")
    try:
        sig = float(s.lowpass_sigma_deg)
    except (TypeError, ValueError):
        sig = float("nan")
    if not 0.0 <= sig <= 90.0:
        raise InputError(f"setting 'lowpass_sigma_deg': expected degrees in [0, 90], got {s.lowpass_sigma_deg!r}")
    object.__setattr__(s, "lowpass_sigma_deg", sig)
    if isinstance(s.indirect, bool):  # scene files may say indirect = true
        object.__setattr__(s, "indirect", "on" if s.indirect else "off")
    if s.indirect not in INDIRECTS:
        raise InputError(f"setting 'indirect': expected one of {', '.join(INDIRECTS)}, got {s.indirect!r}")
    if s.indirect != "off" and s.method not in INDIRECT_METHODS:
        raise InputError(f"setting 'indirect': method {s.method!r} has no indirect bounce "
                         f"(expected one of {', '.join(INDIRECT_METHODS)})")
    if s.indirect == "onscreen" and s.method not in RAY_TRACED:
        raise InputError(f"setting 'indirect': 'onscreen' (on-screen senders only) is for the ray-traced "
                         f"{' and '.join(RAY_TRACED)}; a screen-space bounce sees only on-screen senders anyway")


def _thickness(v) -> float | str:
    """A thickness in world units (a finite number > 0) or a multiple of R ("<k>R", k > 0), normalised."""
    text = v.strip() if isinstance(v, str) else None
    try:
        if text is not None and text[-1:] in ("R", "r"):
            k = float(text[:-1])
            if math.isfinite(k) and k > 0.0:
                return f"{k:g}R"
        elif not isinstance(v, bool):
            t = float(v)
            if math.isfinite(t) and 0.0 < t <= MAX_RADIUS:
                return t
    except (TypeError, ValueError):
        pass
    raise InputError(f"setting 'thickness': expected world units > 0 or a multiple of R such as '0.5R', got {v!r}")


def thickness_world(settings: Settings, radius: float) -> float:
    """The bitmask's thickness in world units for occlusion radius `radius`."""
    t = settings.thickness
    return float(t[:-1]) * radius if isinstance(t, str) else float(t)


def settings_from_dict(d: dict, source: str, base: Settings | None = None) -> Settings:
    """Settings from a scene file's [render] table (keys checked against the dataclass)."""
    unknown = sorted(set(d) - set(FIELD_NAMES))
    if unknown:
        raise InputError(f"{source}: unknown render setting '{unknown[0]}' (expected {', '.join(FIELD_NAMES)})")
    base = base or Settings()
    values = dict(d)
    if isinstance(values.get("radius"), str) and values["radius"].strip().lower() in ("inf", "infinity"):
        values["radius"] = math.inf
    try:
        return base.with_(**values)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None


def resolve_radius(settings: Settings, scene_diag: float, scene_radius: float | None = None) -> float:
    """The occlusion radius in world units: the setting, else the scene file's, else 10% of the
    scene's bounding-box diagonal."""
    if settings.radius is not None:
        return settings.radius
    if scene_radius is not None:
        return float(settings.with_(radius=scene_radius).radius)
    return 0.1 * max(scene_diag, 1e-6)


MAX_THREADS = 1024
THREADS_ENV = "WARP_SSHAO_THREADS"


def threads_from_env() -> int | None:
    """WARP_SSHAO_THREADS as a worker count (None when unset or empty); InputError when it is not a
    whole number in 1..MAX_THREADS."""
    env = os.environ.get(THREADS_ENV, "").strip()
    if not env:
        return None
    try:
        n = int(env)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_THREADS:
        shown = env if len(env) <= 40 else env[:40] + "..."
        raise InputError(f"environment variable {THREADS_ENV}: expected a whole number of threads in "
                         f"1..{MAX_THREADS}, got {shown!r}")
    return n
