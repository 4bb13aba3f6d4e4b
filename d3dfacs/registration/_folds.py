"""The fold test of :func:`d3dfacs.registration.warp.fold_mask` in one pass.

Kept apart from :mod:`.warp` so that importing the warp functions does not
import numba (its import and the kernel's compile are paid only by callers
that count folds).
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def fold_mask_kernel(warp):
    """``jacobian_determinant(warp) <= 0`` for a float32 ``(rows, cols, 2)``
    warp with at least 2 rows and 2 columns: forward differences in float64
    (exact for float32 positions), the last column/row repeating the one
    before, ``det = dX/dx * dY/dy - dX/dy * dY/dx``."""
    rows, cols = warp.shape[0], warp.shape[1]
    out = np.empty((rows, cols), np.bool_)
    for r in range(rows):
        r0 = r if r < rows - 1 else rows - 2
        for c in range(cols):
            c0 = c if c < cols - 1 else cols - 2
            xdx = np.float64(warp[r, c0 + 1, 0]) - np.float64(warp[r, c0, 0])
            ydx = np.float64(warp[r, c0 + 1, 1]) - np.float64(warp[r, c0, 1])
            xdy = np.float64(warp[r0 + 1, c, 0]) - np.float64(warp[r0, c, 0])
            ydy = np.float64(warp[r0 + 1, c, 1]) - np.float64(warp[r0, c, 1])
            out[r, c] = xdx * ydy - xdy * ydx <= 0.0
    return out
