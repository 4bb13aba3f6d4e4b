"""The OBJ reader's face-corner errors, worded by a kernel compiled on demand.

:func:`d3dfacs.io._obj_kernels._parse` parses face corners with an inlined
fast copy of :func:`_parse_corner`; on a bad corner it records only where
(``_E_CORNER``, the line, the corner's offset and the v/vt/vn counts seen so
far) and :func:`d3dfacs.io.obj.read_obj` calls :func:`word_corner_error`,
which re-parses that one corner to say what is wrong with it. These kernels
are thus compiled only for a file with a bad corner, not on every install's
first read (about 0.6 CPU-s; issue 15, cold start).
"""
from __future__ import annotations

import numba
import numpy as np

from ._obj_kernels import _BYTES, _ERR, _I8, _ends_token, _fail, _parse_index, _token_end
from ._obj_codes import _E_INDEX_HIGH, _E_INDEX_LOW, _E_INDEX_TOKEN, _E_INDEX_ZERO


@numba.njit(_I8(_I8, _I8, _I8, _I8, _I8, _I8, numba.boolean, _BYTES, _ERR), cache=True)
def _resolve(raw, seen, total, kind, line, start, overflow, data, err):
    """A 1-based or negative (relative) OBJ index as a 0-based one, or -1."""
    n = data.shape[0]
    if overflow or raw > total:
        _fail(err, _E_INDEX_HIGH, line, start, _token_end(data, start, n), kind, total, 0)
        return -1
    if raw == 0:
        _fail(err, _E_INDEX_ZERO, line, start, _token_end(data, start, n), kind, total, 0)
        return -1
    if raw > 0:
        return raw - 1
    if seen + raw < 0:
        _fail(err, _E_INDEX_LOW, line, start, _token_end(data, start, n), kind, seen, 0)
        return -1
    return seen + raw


@numba.njit(numba.types.UniTuple(_I8, 5)(_BYTES, _I8, _I8, _I8, _I8, _I8, _I8, _I8, _I8, _I8,
                                         _ERR), cache=True)
def _parse_corner(data, j, n, line, nv, nvt, nvn, total_v, total_vt, total_vn, err):
    """Parse one face corner ``v``, ``v/vt``, ``v/vt/vn`` or ``v//vn``.

    Returns ``(v, vt, vn, form, j)``: 0-based indices (0 where absent), the
    form (0-3) and the index past the corner, or ``j = -1`` on failure with
    ``err`` filled. The parser inlines a fast copy of this, and only
    :func:`word_corner_error` calls it (as a call per corner it would double
    the parse time).
    """
    start = j
    raw_v, j, ok, over_v = _parse_index(data, j, n)
    form = 0
    raw_t = 0
    raw_n = 0
    over_t = False
    over_n = False
    if ok and j < n and data[j] == 47:  # '/'
        j += 1
        if j < n and data[j] == 47:
            form = 3
            raw_n, j, ok, over_n = _parse_index(data, j + 1, n)
        else:
            form = 1
            raw_t, j, ok, over_t = _parse_index(data, j, n)
            if ok and j < n and data[j] == 47:
                form = 2
                raw_n, j, ok, over_n = _parse_index(data, j + 1, n)
    if not ok or not _ends_token(data, j, n):
        _fail(err, _E_INDEX_TOKEN, line, start, _token_end(data, start, n), 0, 0, 0)
        return 0, 0, 0, form, -1
    cv = _resolve(raw_v, nv, total_v, 0, line, start, over_v, data, err)
    if cv < 0:
        return 0, 0, 0, form, -1
    ct = 0
    cn = 0
    if form == 1 or form == 2:
        ct = _resolve(raw_t, nvt, total_vt, 1, line, start, over_t, data, err)
        if ct < 0:
            return 0, 0, 0, form, -1
    if form >= 2:
        cn = _resolve(raw_n, nvn, total_vn, 2, line, start, over_n, data, err)
        if cn < 0:
            return 0, 0, 0, form, -1
    return cv, ct, cn, form, j


def word_corner_error(buffer: np.ndarray, err: np.ndarray, totals: tuple[int, int, int]) -> None:
    """Refill ``err`` (code ``_E_CORNER``) with the corner's own error code.

    Parameters
    ----------
    buffer : (n,) readonly uint8 array
        The file.
    err : (8,) int64 array
        As :func:`~d3dfacs.io._obj_kernels._parse` left it: the line, the
        corner's offset and the v/vt/vn counts seen before it.
    totals : (int, int, int)
        The file's v, vt and vn counts.
    """
    line, start, seen = int(err[1]), int(err[2]), [int(x) for x in err[4:7]]
    err[:] = 0
    _parse_corner(buffer, start, buffer.shape[0], line, *seen, *totals, err)
