"""Occlusion methods, registered by name with one signature:
``METHODS[name](gbuffer, frame, settings) -> OcclusionResult``."""
from .common import Frame, OcclusionResult  # noqa: F401  (re-exported)
from .horizon import gtao, vbao
from .raytraced import gt, reference
from .ssao import ssao
from .ssdo import ssdo
from .sshao import sshao

METHODS = {"ssao": ssao, "sshao": sshao, "ssdo": ssdo, "gtao": gtao, "vbao": vbao, "gt": gt, "reference": reference}
