"""Occlusion methods, registered by name with one signature:
``METHODS[name](gbuffer, frame, settings) -> OcclusionResult``."""
from .common import Frame, OcclusionResult
from .ssao import ssao
from .ssdo import ssdo
from .sshao import sshao

METHODS = {"ssao": ssao, "sshao": sshao, "ssdo": ssdo}

from .raytraced import gt, reference  # noqa: E402  (ray-traced truth; imports common like the others)

METHODS.update(gt=gt, reference=reference)
