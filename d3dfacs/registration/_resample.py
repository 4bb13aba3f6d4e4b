"""The decoder of :mod:`.warp_codec` in one pass over the pixels.

Kept apart from :mod:`.warp_codec` so that importing it does not import
numba. Why hand-written: with OpenCV, decoding is a ``cv2.resize`` and a
crop per component, then an identity add and a residual add, each a pass
over the whole frame; one loop is 1.2-1.4x faster in most runs of
``benchmarks/bench_views.py`` ("warp decode": ~3 ms a 1024x1280 warp; once
0.8x on a busy machine), and it is the decoder's one definition.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def decode_kernel(nodes, residual, step, factor, identity, out_x, out_y):
    """Decode ``nodes (m_rows, m_cols, 2)`` int16 codes (and ``residual (2,
    rows, cols)`` int16, or a ``(2, 0, 0)`` array for none) into ``out_x``,
    ``out_y`` ``(rows, cols)`` float32 px.

    Pixel ``(r, c)`` sits at node coordinate ``(r / factor, c / factor)``
    (``factor`` odd; the node grid :func:`~.warp_codec.basis` describes):
    the displacement is the bilinear interpolation of the four nodes around
    it, plus the residual, times ``step``; ``identity`` adds ``(c, r)``.
    float32 arithmetic, as the previous ``cv2.resize`` decoding.
    """
    rows, cols = out_x.shape
    m_rows, m_cols = nodes.shape[0], nodes.shape[1]
    with_residual = residual.shape[1] == rows and residual.shape[2] == cols
    # Separable: per row, the two node rows interpolated once; then each
    # node interval's pixels from its two ends, then the residual and the
    # identity added in plain loops the compiler vectorises.
    t_col = np.empty(cols, np.float32)
    for c in range(cols):
        t_col[c] = (c % factor) / factor
    row_x = np.empty(m_cols, np.float32)
    row_y = np.empty(m_cols, np.float32)
    fstep = np.float32(step)
    for r in range(rows):
        i0 = min(r // factor, max(m_rows - 2, 0))
        i1 = min(i0 + 1, m_rows - 1)
        fr = np.float32((r - i0 * factor) / factor)
        for j in range(m_cols):
            row_x[j] = ((1 - fr) * nodes[i0, j, 0] + fr * nodes[i1, j, 0]) * fstep
            row_y[j] = ((1 - fr) * nodes[i0, j, 1] + fr * nodes[i1, j, 1]) * fstep
        ox, oy = out_x[r], out_y[r]
        if m_cols == 1:
            ox[:] = row_x[0]
            oy[:] = row_y[0]
        for j in range(m_cols - 1):
            ax, bx, ay, by = row_x[j], row_x[j + 1], row_y[j], row_y[j + 1]
            # The last interval also holds the pixel on its last node (t = 1).
            end = cols if j == m_cols - 2 else min((j + 1) * factor, cols)
            for c in range(j * factor, end):
                t = t_col[c] if c < (j + 1) * factor else np.float32(1.0)
                ox[c] = (1 - t) * ax + t * bx
                oy[c] = (1 - t) * ay + t * by
        if with_residual:
            rx, ry = residual[0, r], residual[1, r]
            for c in range(cols):
                ox[c] += rx[c] * fstep
                oy[c] += ry[c] * fstep
        if identity:
            for c in range(cols):
                ox[c] += c
                oy[c] += r
