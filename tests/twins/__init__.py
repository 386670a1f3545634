"""Slow, obvious twins of the kernels, for the tests (and tools/peer_numpy.py)."""
