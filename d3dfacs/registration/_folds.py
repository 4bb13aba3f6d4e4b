"""The fold test of :func:`d3dfacs.registration.warp.fold_mask` in one pass.

Kept apart from :mod:`.warp` so that importing the warp functions does not
import numba (its import and the kernel's compile are paid only by callers
that count folds).
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def fold_mask_kernel(x, y):
    """``jacobian_determinant(warp) <= 0`` for a warp's float32 ``x`` and ``y``
    planes, ``(rows, cols)`` with at least 2 rows and 2 columns: forward
    differences in float64 (exact for float32 positions), the last
    column/row repeating the one before, ``det = dX/dx * dY/dy - dX/dy * dY/dx``."""
    rows, cols = x.shape
    out = np.empty((rows, cols), np.bool_)
    for r in range(rows):
        r0 = r if r < rows - 1 else rows - 2
        for c in range(cols):
            c0 = c if c < cols - 1 else cols - 2
            xdx = np.float64(x[r, c0 + 1]) - np.float64(x[r, c0])
            ydx = np.float64(y[r, c0 + 1]) - np.float64(y[r, c0])
            xdy = np.float64(x[r0 + 1, c]) - np.float64(x[r0, c])
            ydy = np.float64(y[r0 + 1, c]) - np.float64(y[r0, c])
            out[r, c] = xdx * ydy - xdy * ydx <= 0.0
    return out
