"""Probes of the machine's own scaling through the thread pool (``bench.host_scaling``): one kernel
that only computes, one that only streams memory."""
import warp as wp


@wp.kernel
def compute_chain(row0: int, out: wp.array2d(dtype=float)):
    r, col = wp.tid()
    x = float(col)
    for _i in range(256):
        x = x * 0.999 + 0.5
    out[row0 + r, col] = x


@wp.kernel
def stream_copy(row0: int, src: wp.array2d(dtype=wp.vec4), out: wp.array2d(dtype=wp.vec4)):
    r, col = wp.tid()
    out[row0 + r, col] = src[row0 + r, col] * 2.0
