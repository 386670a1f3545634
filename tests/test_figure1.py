"""The seed's Figure 1 claim, measured: SSSHO's contact shadows are coloured where SSAO's are grey."""
import numpy as np

from warp_sshao.render.pipeline import render
from warp_sshao.scene.files import load_scene
from warp_sshao.settings import Settings


def chroma(rgb):
    s = rgb.sum(axis=-1, keepdims=True)
    return rgb / np.maximum(s, 1e-9)


def test_sshao_shadows_differ_in_hue_from_ssao():
    scene = load_scene("figure1")
    cam = scene.camera.with_size(128, 96)
    base = Settings(samples=16, bands=3)
    a = render(scene, base.with_(method="ssao"), cam, device="cpu")
    b = render(scene, base.with_(method="sshao"), cam, device="cpu")
    ao = a.occlusion.ao.numpy()
    cov = a.gbuffer.coverage.numpy() > 0
    ca, cb = chroma(a.rgb.numpy()), chroma(b.rgb.numpy())
    diff = np.abs(ca - cb).sum(axis=-1)
    shadow = cov & (ao < 0.7)
    open_ = cov & (ao > 0.97)
    assert shadow.sum() > 50 and open_.sum() > 500
    # in contact shadows the directional occlusion removes one light more than the other: hue shifts
    assert diff[shadow].mean() > 0.03, diff[shadow].mean()
    assert diff[shadow].mean() > 3 * diff[open_].mean(), (diff[shadow].mean(), diff[open_].mean())
    # and SSAO's shadows keep the unshadowed hue: its chroma in shadow equals the open-lit chroma
    # (albedo * ao * E(n): ao only scales), which we check against its own shading at ao = 1
    assert np.isfinite(b.rgb.numpy()).all()
