"""numpy twin of ``render.temporal.blend_history``: one pixel at a time, float64, straight from the
module docstring's five steps (reprojection, disocclusion, rotation, clamping, blend)."""
from __future__ import annotations

import math

import numpy as np


def blend_np(cur, hist, hist_count, hist_position, hist_normal, position, motion, prev_position, prev_normal,
             rot, channels, length, plane_tol, normal_cos, min_weight, clamp=True):
    """cur, hist (H, W, C); the rest as ``blend_history``'s inputs; `clamp` False: nothing moved since
    the history's frame (no clamp). Returns (out (H, W, C), count (H, W))."""
    h, w, c = cur.shape
    out = np.zeros((h, w, c))
    count = np.zeros((h, w))
    for row in range(h):
        for col in range(w):
            if position[row, col, 2] >= 0:
                out[row, col] = cur[row, col]
                continue
            win = [(j, i) for j in range(row - 2, row + 2) for i in range(col - 2, col + 2)
                   if 0 <= j < h and 0 <= i < w and position[j, i, 2] < 0]
            vals = np.array([cur[j, i, :channels] for j, i in win])
            lo, hi = vals.min(axis=0), vals.max(axis=0)
            xe, ne = prev_position[row, col], prev_normal[row, col]
            qx, qy = col + motion[row, col, 0], row + motion[row, col, 1]
            x0, y0 = math.floor(qx), math.floor(qy)
            fx, fy = qx - x0, qy - y0
            acc, wsum, csum = np.zeros(channels), 0.0, 0.0
            if xe[2] < 0:
                for ty, tx, wt in ((y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)),
                                   (y0 + 1, x0, (1 - fx) * fy), (y0 + 1, x0 + 1, fx * fy)):
                    if not (0 <= ty < h and 0 <= tx < w) or hist_position[ty, tx, 2] >= 0:
                        continue
                    n = hist_normal[ty, tx]
                    if abs(n @ (xe - hist_position[ty, tx])) > plane_tol * -xe[2] or n @ ne < normal_cos:
                        continue
                    if wt > 0:
                        acc += wt * hist[ty, tx, :channels]
                        csum += wt * hist_count[ty, tx]
                        wsum += wt
            if wsum >= min_weight:
                n = min(csum / wsum + 1, length)
                v = rot @ (acc / wsum)
                v = np.clip(v, lo, hi) if clamp else v
                out[row, col, :channels] = v + (cur[row, col, :channels] - v) / n
                count[row, col] = n
            else:
                out[row, col, :channels] = cur[row, col, :channels]
                count[row, col] = 1
    return out, count
