"""The error codes the OBJ parser's kernels return, worded by :mod:`d3dfacs.io.obj`.

A module of their own, below the kernels and the reader both, so that the
kernels need not import the reader that imports them.
"""
from __future__ import annotations

(_E_NUMBER, _E_FEW_COORDS, _E_FEW_CORNERS, _E_INDEX_TOKEN, _E_INDEX_ZERO,
 _E_INDEX_HIGH, _E_INDEX_LOW, _E_MIXED_LINE, _E_MIXED_FILE, _E_STATEMENT,
 _E_INTERNAL, _E_CORNER) = range(1, 13)  # _E_CORNER: one of the _E_INDEX_* (_obj_corner)
