"""Occlusion methods, registered by name with one signature:
``METHODS[name](gbuffer, frame, settings) -> OcclusionResult``."""
from ...settings import METHODS as _NAMES
from .common import Frame, OcclusionResult  # noqa: F401  (re-exported)
from .horizon import gtao, vbao
from .raytraced import gt, reference
from .ssao import ssao
from .ssdo import ssdo
from .sshao import sshao

METHODS = {"ssao": ssao, "sshao": sshao, "ssdo": ssdo, "gtao": gtao, "vbao": vbao, "gt": gt, "reference": reference}
if set(METHODS) != set(_NAMES) - {"gbuffer"}:  # settings.METHODS is the one list of names
    raise ImportError(f"occlusion methods {sorted(METHODS)} do not implement settings.METHODS {list(_NAMES)}")
