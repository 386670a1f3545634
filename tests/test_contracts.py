"""One source for each contract: scene [render] keys are the Settings fields, method names, EXR
channels, the image size limit."""
import dataclasses
import re
from pathlib import Path

import pytest
import tomllib

from warp_sshao.cli.main import _build_parser, main
from warp_sshao.settings import CHOICES, MAX_SIDE, METHODS, Settings

ROOT = Path(__file__).resolve().parent.parent
BOX = '[[mesh]]\nshape = "box"\n'


def _other_value(f: dataclasses.Field):
    """A valid value of Settings field `f` other than its default, in TOML syntax."""
    d = getattr(Settings(), f.name)
    if f.name in CHOICES:
        return next(f'"{c}"' for c in CHOICES[f.name] if c != d)
    if isinstance(d, bool):
        return str(not d).lower()
    if isinstance(d, int):
        return str(d + 1)
    if isinstance(d, float):
        return repr(d / 2 if d else 0.5)
    if f.name == "thickness":
        return '"0.7R"'
    if d is None and f.name == "radius":
        return "0.25"
    raise AssertionError(f"no test value for the new setting {f.name!r} ({f.type}): add one here")


def _load(tmp_path, render_table: str, *argv):
    from warp_sshao.cli.options import load_inputs

    p = tmp_path / "s.toml"
    p.write_text(BOX + "[render]\n" + render_table)
    args = _build_parser().parse_args(["render", str(p), "--width", "8", "--height", "8", *argv])
    return load_inputs(args)[2]


@pytest.mark.parametrize("field", dataclasses.fields(Settings), ids=lambda f: f.name)
def test_every_settings_field_is_a_render_key(tmp_path, field):
    text = _other_value(field)
    settings = _load(tmp_path, f"{field.name} = {text}\n")
    assert getattr(settings, field.name) == tomllib.loads(f"v = {text}")["v"] != getattr(Settings(), field.name)


def test_distances_sphere_in_a_scene_file(tmp_path):
    assert _load(tmp_path, 'distances = "sphere"\n').distances == "sphere"
    assert _load(tmp_path, 'distances = "sphere"\n', "--distances", "volume").distances == "volume"


def test_estimator_defaults_follow_the_method_and_yield_to_given_values(tmp_path):
    from warp_sshao.settings import ESTIMATOR_DEFAULTS, ESTIMATORS, PER_ESTIMATOR, estimator_defaults

    assert set(ESTIMATOR_DEFAULTS) - {None} <= set(ESTIMATORS)
    for est, (method, visibility) in ESTIMATORS.items():
        s = Settings(method=method, visibility=visibility)
        assert {n: getattr(s, n) for n in PER_ESTIMATOR} == estimator_defaults(method, visibility)
    horizon = Settings(visibility="horizon")
    assert (horizon.slices, horizon.steps) != (Settings().slices, Settings().steps)
    # changing the estimator re-takes its defaults, a value given stays
    assert horizon.with_(visibility="bitmask") == Settings(visibility="bitmask")
    assert horizon.with_(steps=5).with_(visibility="bitmask").steps == 5
    # a scene file's value and a flag win over the estimator's default
    assert _load(tmp_path, 'visibility = "horizon"\nslices = 3\n').slices == 3
    assert _load(tmp_path, 'visibility = "horizon"\n', "--visibility", "bitmask").slices == Settings().slices
    assert _load(tmp_path, 'visibility = "horizon"\n', "--steps", "6").slices == horizon.slices


def test_method_names_have_one_source():
    from warp_sshao.render.occlusion import METHODS as REGISTRY

    assert set(REGISTRY) == set(METHODS) - {"gbuffer"}
    render = next(a for a in _build_parser()._subparsers._group_actions[0].choices["render"]._actions
                  if a.dest == "method")
    assert tuple(render.choices) == tuple(METHODS)


def test_exr_channels_have_one_source(tmp_path):
    from warp_sshao.io import EXR_CHANNELS, channel_names, read_exr

    out = tmp_path / "r.exr"
    assert main(["render", "corner", "--width", "16", "--height", "12", "--samples", "2", "--bands", "2",
                 "--quiet", "--out", str(out)]) == 0
    written = set(read_exr(out)[0])
    known = {n for b in EXR_CHANNELS for n in channel_names(b, 4)}
    assert written <= known and written >= set(channel_names("shT", 4)) | {"R", "A", "prim_index"}
    # docs/conventions.md names every channel: `R, G, B`, `position.X/.Y/.Z`, `shT.0` .. `shT.<L^2-1>`
    documented = set()
    for token in re.findall(r"`([^`]+)`", (ROOT / "docs" / "conventions.md").read_text()):
        for part in (p.strip() for p in token.split(",")):
            first, *more = part.split("/")
            documented |= {first} | {first.rsplit(".", 1)[0] + m for m in more}
    missing = [n for b in EXR_CHANNELS for n in channel_names(b, 1) if n not in documented]
    assert not missing, missing


@pytest.mark.parametrize("command", ["render", "inspect", "validate", "bench"])
def test_one_image_size_limit(command, capsys):
    assert main([command, "--width", str(MAX_SIDE + 1), "--height", "8"]) == 2
    assert f"expected 1..{MAX_SIDE} pixels" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([command, "--help"])
    assert f"1..{MAX_SIDE}" in capsys.readouterr().out
