"""The numba kernels of the OBJ reader (:func:`d3dfacs.io.obj.read_obj`).

A module of their own so that importing :mod:`d3dfacs.io.obj` (for the
writer, :class:`~d3dfacs.io.obj.ObjMesh` or the input helpers the other
readers share) neither imports numba nor loads or compiles a kernel: that
happens on the first :func:`~d3dfacs.io.obj.read_obj` (issue 15, cold
start). The kernels return error codes; :mod:`d3dfacs.io.obj` words them.
"""
from __future__ import annotations

import numba
import numpy as np

from ._obj_codes import (_E_CORNER, _E_FEW_COORDS, _E_FEW_CORNERS, _E_INTERNAL, _E_MIXED_FILE,
                  _E_MIXED_LINE, _E_NUMBER, _E_STATEMENT)

# Exact powers of ten: 10**22 is the largest that a float64 holds exactly.
_POW10 = np.array([10.0 ** k for k in range(23)])
_MANTISSA_LIMIT = 2 ** 53

# Line kinds
_OTHER, _V, _VT, _VN, _F, _BAD, _BLANK = 0, 1, 2, 3, 4, 5, 6

# Byte classes: 0 token byte, 1 white space (CR included, so CRLF files
# parse as LF files with trailing blanks), 2 end of statement ('\n' or '#').
_CLASS = np.zeros(256, dtype=np.uint8)
_CLASS[[32, 9, 11, 12, 13]] = 1
_CLASS[[10, 35]] = 2


@numba.njit(cache=True, inline="always")
def _is_digit(c):
    return 48 <= c <= 57


@numba.njit(cache=True, inline="always")
def _at_end(data, i, n):
    return i >= n or _CLASS[data[i]] == 2


@numba.njit(cache=True, inline="always")
def _ends_token(data, i, n):
    return i >= n or _CLASS[data[i]] != 0


@numba.njit(cache=True, inline="always")
def _skip_space(data, i, n):
    while i < n and _CLASS[data[i]] == 1:
        i += 1
    return i


@numba.njit(cache=True, inline="always")
def _token_end(data, i, n):
    while i < n and _CLASS[data[i]] == 0:
        i += 1
    return i


@numba.njit(cache=True, inline="always")
def _next_line(data, i, n):
    """Index just past the next ``\\n`` at or after ``i`` (or ``n``)."""
    while i < n and data[i] != 10:
        i += 1
    return i + 1


@numba.njit(cache=True)
def _keyword(data, i, n):
    """Classify the statement whose first byte is at ``i``; return the kind
    and the index just past the keyword."""
    j = _token_end(data, i, n)
    length = j - i
    if length == 0:
        return _BLANK, j
    c0 = data[i]
    if c0 == 118:  # 'v'
        if length == 1:
            return _V, j
        if length == 2 and data[i + 1] == 116:
            return _VT, j
        if length == 2 and data[i + 1] == 110:
            return _VN, j
    elif c0 == 102 and length == 1:  # 'f'
        return _F, j
    # Other statements (mtllib, usemtl, o, g, s, l, vp, ...) start with a
    # letter and are skipped; anything else is not OBJ.
    if (65 <= c0 <= 90) or (97 <= c0 <= 122) or c0 == 95:
        return _OTHER, j
    return _BAD, j


@numba.njit(cache=True)
def _scan(data):
    """First pass: counts of v, vt, vn lines and of face triangles."""
    n = data.shape[0]
    counts = np.zeros(4, dtype=np.int64)
    i = 0
    while i < n:
        i = _skip_space(data, i, n)
        kind, j = _keyword(data, i, n)
        if kind == _V:
            counts[0] += 1
        elif kind == _VT:
            counts[1] += 1
        elif kind == _VN:
            counts[2] += 1
        elif kind == _F:
            corners = 0
            j = _skip_space(data, j, n)
            while not _at_end(data, j, n):
                j = _skip_space(data, _token_end(data, j, n), n)
                corners += 1
            if corners > 2:
                counts[3] += corners - 2
        i = _next_line(data, j, n)
    return counts


@numba.njit(cache=True, inline="always")
def _parse_float(data, i, n):
    """Parse a decimal number starting at ``data[i]``.

    Returns ``(value, j, status)`` with ``j`` just past the number and status
    0 (exact value), 1 (valid number outside the exact fast path: the caller
    re-parses it with Python) or 2 (not a number). The fast path is an
    integer mantissa below 2**53 and one multiply or divide by an exact power
    of ten (|exponent| <= 22), a single correctly rounded operation, hence
    equal to ``float(token)``.
    """
    negative = False
    if i < n and (data[i] == 45 or data[i] == 43):
        negative = data[i] == 45
        i += 1
    mantissa = 0
    exponent = 0
    digits = 0
    inexact = False
    while i < n and _is_digit(data[i]):
        if not inexact:
            mantissa = mantissa * 10 + (data[i] - 48)
            inexact = mantissa >= _MANTISSA_LIMIT
        digits += 1
        i += 1
    if i < n and data[i] == 46:  # '.'
        i += 1
        while i < n and _is_digit(data[i]):
            if not inexact:
                mantissa = mantissa * 10 + (data[i] - 48)
                exponent -= 1
                inexact = mantissa >= _MANTISSA_LIMIT
            digits += 1
            i += 1
    if digits == 0:
        return 0.0, i, 2
    if i < n and (data[i] == 101 or data[i] == 69):  # 'e' or 'E'
        i += 1
        sign = 1
        if i < n and (data[i] == 45 or data[i] == 43):
            sign = -1 if data[i] == 45 else 1
            i += 1
        exp_digits = 0
        value = 0
        while i < n and _is_digit(data[i]):
            if value < 100000:
                value = value * 10 + (data[i] - 48)
            exp_digits += 1
            i += 1
        if exp_digits == 0:
            return 0.0, i, 2
        exponent += sign * value
    if inexact:
        return 0.0, i, 1
    if mantissa == 0:
        result = 0.0
    elif 0 <= exponent <= 22:
        result = float(mantissa) * _POW10[exponent]
    elif -22 <= exponent < 0:
        result = float(mantissa) / _POW10[-exponent]
    else:
        return 0.0, i, 1
    return (-result if negative else result), i, 0


# Called, not inlined (numba's inline="always" copies and re-types the IR at
# each of its 8 call sites): about 1 CPU-s less first compile, and the parse
# is no slower (16.3 vs 17.5 ms for a 30K-vertex frame on the reference
# machine; LLVM keeps the hot loop smaller). Issue 15, cold start.
@numba.njit(cache=True)
def _parse_index(data, i, n):
    """Parse a signed integer; returns ``(value, j, ok, overflow)``."""
    negative = False
    if i < n and (data[i] == 45 or data[i] == 43):
        negative = data[i] == 45
        i += 1
    value = 0
    start = i
    while i < n and _is_digit(data[i]):
        value = value * 10 + (data[i] - 48)
        i += 1
    # More than 15 digits cannot be a valid index and might wrap around.
    overflow = i - start > 15
    return (-value if negative else value), i, i > start, overflow


# Explicit signatures on the error helpers: without them numba compiles one
# copy per call site's literal arguments (23 of _fail, 6 of _resolve in
# _obj_corner), about 4 of the reader's 11 s of first compile (issue 15).
_BYTES = numba.types.Array(numba.uint8, 1, "C", readonly=True)
_ERR = numba.int64[::1]
_I8 = numba.int64


@numba.njit(numba.void(_ERR, _I8, _I8, _I8, _I8, _I8, _I8, _I8), cache=True)
def _fail(err, code, line, start, stop, a, b, c):
    err[0] = code
    err[1] = line
    err[2] = start
    err[3] = stop
    err[4] = a
    err[5] = b
    err[6] = c


@numba.njit(cache=True, inline="always")
def _parse_coords(data, j, n, out, row, needed, kind, line, err):
    """Parse the numbers of one v/vt/vn statement into ``out[row]``.

    Tokens outside the exact fast path are stored as NaN and re-parsed by
    the caller. Returns the index past the statement, or -1 on failure
    (with ``err`` filled).
    """
    # A fixed-count loop for the columns kept, then a check of any extra
    # columns: about 1.5x faster than a single open loop.
    for count in range(needed):
        j = _skip_space(data, j, n)
        if _at_end(data, j, n):
            _fail(err, _E_FEW_COORDS, line, j, j, count, needed, kind)
            return -1
        start = j
        value, j, status = _parse_float(data, j, n)
        if status == 2 or not _ends_token(data, j, n):
            _fail(err, _E_NUMBER, line, start, _token_end(data, start, n), count, 0, kind)
            return -1
        out[row, count] = value if status == 0 else np.nan
    j = _skip_space(data, j, n)
    if _at_end(data, j, n):
        return j
    return _check_extra_numbers(data, j, n, needed, kind, line, err)


@numba.njit(cache=True)
def _check_extra_numbers(data, j, n, count, kind, line, err):
    """Check the columns after those kept (``w``, vertex colours); a call
    of its own as it is rare, so its parser is not inlined once more."""
    while not _at_end(data, j, n):
        start = j
        value, j, status = _parse_float(data, j, n)
        if status == 2 or not _ends_token(data, j, n):
            _fail(err, _E_NUMBER, line, start, _token_end(data, start, n), count, 0, kind)
            return -1
        count += 1
        j = _skip_space(data, j, n)
    return j


@numba.njit(cache=True)
def _parse(data, vertices, uvs, normals, faces_v, faces_vt, faces_vn, err, offsets):
    """Second pass: fill the arrays (sized by :func:`_scan`).

    ``offsets[k, row]`` receives the byte offset of the line of each v/vt/vn
    row, to re-parse rare tokens. Returns the face form (0-3 for v, v/vt,
    v/vt/vn, v//vn; -1 without faces); on failure ``err[0]`` is non-zero.
    """
    n = data.shape[0]
    total_v = vertices.shape[0]
    total_vt = uvs.shape[0]
    total_vn = normals.shape[0]
    n_tri = faces_v.shape[0]
    nv = 0
    nvt = 0
    nvn = 0
    tri = 0
    file_form = -1
    form_line = 0
    line = 0
    i = 0
    while i < n:
        line += 1
        line_start = i
        i = _skip_space(data, i, n)
        kind, j = _keyword(data, i, n)
        if kind == _V or kind == _VT or kind == _VN:
            # One call site for the three kinds keeps the compiled code (and
            # numba's compile time) small.
            k = kind - _V
            if k == 0:
                out, row, needed = vertices, nv, 3
            elif k == 1:
                out, row, needed = uvs, nvt, 2
            else:
                out, row, needed = normals, nvn, 3
            if row >= out.shape[0]:
                _fail(err, _E_INTERNAL, line, i, j, 0, 0, 0)
                return file_form
            j = _parse_coords(data, j, n, out, row, needed, k, line, err)
            if j < 0:
                return file_form
            offsets[k, row] = line_start
            if k == 0:
                nv += 1
            elif k == 1:
                nvt += 1
            else:
                nvn += 1
        elif kind == _F:
            # Corners 1-3 make the first triangle; each further corner adds
            # one (fan triangulation). Fixed-count first loop for speed.
            first_v = first_t = first_n = 0
            prev_v = prev_t = prev_n = 0
            line_form = -1
            corners = 0
            while True:
                j = _skip_space(data, j, n)
                if _at_end(data, j, n):
                    break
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
                good = ok and _ends_token(data, j, n)
                cv = ct = cn = 0
                if good:
                    if 0 < raw_v <= total_v and not over_v:
                        cv = raw_v - 1
                    elif raw_v < 0 and nv + raw_v >= 0 and not over_v:
                        cv = nv + raw_v
                    else:
                        good = False
                if good and (form == 1 or form == 2):
                    if 0 < raw_t <= total_vt and not over_t:
                        ct = raw_t - 1
                    elif raw_t < 0 and nvt + raw_t >= 0 and not over_t:
                        ct = nvt + raw_t
                    else:
                        good = False
                if good and form >= 2:
                    if 0 < raw_n <= total_vn and not over_n:
                        cn = raw_n - 1
                    elif raw_n < 0 and nvn + raw_n >= 0 and not over_n:
                        cn = nvn + raw_n
                    else:
                        good = False
                if not good:
                    # Worded by _obj_corner.word_corner_error, from what was seen so far
                    _fail(err, _E_CORNER, line, start, start, nv, nvt, nvn)
                    return file_form
                if form != line_form:
                    if line_form != -1:
                        _fail(err, _E_MIXED_LINE, line, start, _token_end(data, start, n),
                              line_form, form, 0)
                        return file_form
                    line_form = form
                    if file_form == -1:
                        file_form = form
                        form_line = line
                    elif form != file_form:
                        _fail(err, _E_MIXED_FILE, line, start, _token_end(data, start, n),
                              file_form, form, form_line)
                        return file_form
                if corners == 0:
                    first_v, first_t, first_n = cv, ct, cn
                elif corners >= 2:
                    if tri >= n_tri:
                        _fail(err, _E_INTERNAL, line, start, j, 0, 0, 0)
                        return file_form
                    faces_v[tri, 0] = first_v
                    faces_v[tri, 1] = prev_v
                    faces_v[tri, 2] = cv
                    faces_vt[tri, 0] = first_t
                    faces_vt[tri, 1] = prev_t
                    faces_vt[tri, 2] = ct
                    faces_vn[tri, 0] = first_n
                    faces_vn[tri, 1] = prev_n
                    faces_vn[tri, 2] = cn
                    tri += 1
                prev_v, prev_t, prev_n = cv, ct, cn
                corners += 1
            if corners < 3:
                _fail(err, _E_FEW_CORNERS, line, i, j, corners, 0, 0)
                return file_form
        elif kind == _BAD:
            _fail(err, _E_STATEMENT, line, i, j, 0, 0, 0)
            return file_form
        i = _next_line(data, j, n)
    return file_form


@numba.njit(cache=True)
def _line_number(data, offset):
    """1-based line number of a byte offset."""
    line = 1
    for i in range(min(offset, data.shape[0])):
        if data[i] == 10:
            line += 1
    return line
