"""Occlusion methods, registered by name with one signature:
``METHODS[name](gbuffer, frame, settings) -> OcclusionResult``."""
from .common import Frame, OcclusionResult
from .ssao import ssao
from .ssdo import ssdo
from .sshao import sshao

METHODS = {"ssao": ssao, "sshao": sshao, "ssdo": ssdo}


def register(name: str):
    """Decorator adding a method to METHODS (used by the ray-traced methods)."""
    def deco(fn):
        METHODS[name] = fn
        return fn
    return deco

from .raytraced import gt, reference  # noqa: E402  (ray-traced truth; imports common like the others)

METHODS.update(gt=gt, reference=reference)
