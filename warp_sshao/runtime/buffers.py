"""Frame buffers that are recycled instead of allocated anew.

A 1280x720 frame writes about 120 MB of buffers. Freshly allocated host memory is paid for again in
page faults on first touch (about 0.4 ms per MB here, 50 ms a frame), so the stages take their
outputs from this pool: a buffer comes back once nothing outside the pool refers to it any more
(the frame that used it was dropped). A buffer someone still holds is never handed out again: the
test is CPython's reference count, which counts views and arrays held by results alike.
"""
from __future__ import annotations

import functools
import sys
import threading

import warp as wp

# Released buffers kept beyond this many bytes are let go (oldest shapes first).
POOL_BYTES = 1 << 30

_POOL: dict[tuple, list[wp.array]] = {}
_LOCK = threading.Lock()
# references to a pooled array while _take inspects it: the pool's list, the loop variable and
# getrefcount's own argument
_IDLE_REFS = 3


def _key(shape, dtype, device) -> tuple:
    shape = (shape,) if isinstance(shape, int) else tuple(int(s) for s in shape)
    return shape, dtype, str(wp.get_device(device))


def _take(key) -> wp.array | None:
    for a in _POOL.get(key, ()):
        if sys.getrefcount(a) <= _IDLE_REFS:
            return a
    return None


@functools.lru_cache(maxsize=None)
def _placeholder(shape: tuple, dtype, device_name: str) -> wp.array:
    return wp.zeros(shape, dtype=dtype, device=device_name)


def placeholder(shape, dtype, device=None) -> wp.array:
    """A small zero array, made once per (shape, dtype, device) and kept, for a kernel argument that a
    launch reads as 0 or not at all (an input the mode does without). Never write to it."""
    return _placeholder(*_key(shape, dtype, device))


def empty(shape, dtype, device=None) -> wp.array:
    """Like ``wp.empty``: contents undefined. The buffer may be one an earlier, dropped frame used."""
    key = _key(shape, dtype, device)
    with _LOCK:
        a = _take(key)
        if a is None:
            a = wp.empty(key[0], dtype=dtype, device=device)
            _POOL.setdefault(key, []).append(a)
            _trim()
        return a


def _trim() -> None:
    idle = [(key, a) for key, lst in _POOL.items() for a in lst if sys.getrefcount(a) <= _IDLE_REFS]
    excess = sum(a.capacity for _, a in idle) - POOL_BYTES
    for key, a in idle:  # oldest shapes first
        if excess <= 0:
            break
        _POOL[key].remove(a)
        if not _POOL[key]:
            del _POOL[key]
        excess -= a.capacity


def clear() -> None:
    """Let go of every pooled buffer (those still in use stay alive with their users)."""
    with _LOCK:
        _POOL.clear()
