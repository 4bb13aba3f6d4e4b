"""Landmark annotation files in the IBUG/menpo ``.pts`` format::

    version: 1
    n_points: 47
    {
    413.250 302.500
    ...
    }

Coordinates are ``x y`` in the IBUG convention, **1-based**: the centre of
the top-left pixel is ``(1, 1)``, as in the 300-W/IBUG annotations and as
menpo reads them (it subtracts 1). d3dfacs works in 0-based pixels (pixel
``[row, col]`` centred at ``(col, row)``, ``schemas/conventions.md``), so
:func:`write_pts` adds ``origin`` and :func:`read_pts` subtracts it. Files
in the 0-based convention (synthetic corpora of raw-corpus version 1) are
read with ``origin=0``.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import InputError, ParameterError
from .obj import _input_bytes


#: The IBUG convention's coordinate of the top-left pixel's centre.
IBUG_ORIGIN = 1


def write_pts(path: str | os.PathLike, points_px: np.ndarray, *,
              origin: int = IBUG_ORIGIN) -> None:
    """Write landmarks as a ``.pts`` file.

    Parameters
    ----------
    path : path-like
    points_px : (n_points, 2) float array
        ``(x, y)`` 0-based pixel positions (see ``schemas/conventions.md``).
    origin : {1, 0}
        The file's coordinate of the top-left pixel centre: 1 (IBUG, the
        default) or 0.
    """
    points_px = np.asarray(points_px, dtype=np.float64) + _origin(origin)
    lines = ["version: 1", f"n_points: {len(points_px)}", "{"]
    lines += [f"{x:.3f} {y:.3f}" for x, y in points_px]
    lines.append("}")
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(lines) + "\n")


def _header_value(text: str, key: str, label: str, line: int) -> str:
    name, _, value = text.partition(":")
    if name.strip().lower() != key or not value.strip():
        raise InputError(f"expected '{key}: <value>', got {text[:40]!r}", source=label, line=line)
    return value.strip()


def _origin(origin) -> int:
    if origin not in (0, 1) or isinstance(origin, bool):
        raise ParameterError(f"origin must be 1 (IBUG) or 0, got {origin!r}")
    return int(origin)


def read_pts(path_or_bytes, *, source: str | None = None,
             expected_points: int | None = None, origin: int = IBUG_ORIGIN) -> np.ndarray:
    """Read a ``.pts`` landmark file.

    Parameters
    ----------
    path_or_bytes : path-like, bytes or binary file object
    source : str, optional
        Label for error messages (defaults to the path).
    expected_points : int, optional
        Refuse a file with any other number of points (47 for D3DFACS).
    origin : {1, 0}
        The file's coordinate of the top-left pixel centre: 1 (IBUG, the
        default) or 0.

    Returns
    -------
    (n_points, 2) float64
        ``(x, y)`` 0-based pixel positions.

    Raises
    ------
    InputError
        Naming the line: a missing or bad ``version``/``n_points`` header,
        a missing ``{`` or ``}``, a bad or non-finite number, a line without
        exactly two numbers, or a point count other than ``n_points`` (or
        ``expected_points``).
    """
    shift = _origin(origin)
    data, label = _input_bytes(path_or_bytes, source)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError("not UTF-8 text", source=label, line=line) from None
    # Keep (line number, content) for non-blank lines only.
    lines = [(k, t.strip()) for k, t in enumerate(text.splitlines(), start=1) if t.strip()]
    position = 0
    if lines and lines[0][1].lower().startswith("version"):
        number, content = lines[0]
        version = _header_value(content, "version", label, number)
        if version not in ("1", "1.0"):
            raise InputError(f"unsupported version {version!r}", source=label, line=number)
        position = 1
    if position >= len(lines):
        raise InputError("no 'n_points' line", source=label, line=len(text.splitlines()) + 1)
    number, content = lines[position]
    value = _header_value(content, "n_points", label, number)
    if not value.isdigit():
        raise InputError(f"n_points {value[:20]!r} is not a count", source=label, line=number)
    n_points = int(value)
    position += 1
    if position >= len(lines) or lines[position][1] != "{":
        where = lines[position][0] if position < len(lines) else number + 1
        raise InputError("expected '{' after n_points", source=label, line=where)
    open_line = lines[position][0]
    body = lines[position + 1:]
    closing = next((k for k, (_, t) in enumerate(body) if t == "}"), None)
    if closing is None:
        end = body[-1][0] + 1 if body else open_line + 1
        raise InputError(f"no closing '}}' for the '{{' on line {open_line} (file truncated?)",
                         source=label, line=end)
    if closing + 1 < len(body):
        raise InputError("text after the closing '}'", source=label,
                         line=body[closing + 1][0])
    rows = body[:closing]
    if len(rows) != n_points:
        raise InputError(f"n_points is {n_points} but {len(rows)} points follow",
                         source=label, line=body[closing][0])
    if expected_points is not None and n_points != expected_points:
        raise InputError(f"{n_points} landmarks, expected {expected_points}",
                         source=label, line=number)
    points = np.empty((n_points, 2), dtype=np.float64)
    for k, (line, content) in enumerate(rows):
        tokens = content.split()
        if len(tokens) != 2:
            raise InputError(f"expected 'x y', got {len(tokens)} values", source=label, line=line)
        try:
            points[k] = [float(tokens[0]), float(tokens[1])]
        except ValueError:
            raise InputError(f"bad number in {content[:40]!r}", source=label, line=line) from None
        if not np.isfinite(points[k]).all():
            raise InputError(f"non-finite landmark {content[:40]!r}", source=label, line=line)
    return points - shift
