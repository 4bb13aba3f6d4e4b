"""Compact storage of dense warp fields: coarse nodes plus a sparse residual.

A warp ``w (rows, cols, 2)`` px (:mod:`d3dfacs.registration.warp`) is stored
as two int16 fixed-point arrays in steps of ``step_px`` (1/16 px):

``nodes (node_count(rows), node_count(cols), 2)``
    the displacement ``d = w - identity`` on a coarse grid, one node every
    ``factor`` px (node ``(i, j)`` sits at pixel ``(x, y) = (j * factor,
    i * factor)``; the last at or beyond the last pixel), fitted by least
    squares over every pixel, ``N = (Br'Br)^-1 Br' D Bc (Bc'Bc)^-1``, where
    ``B`` is the linear-interpolation basis on that grid (:func:`basis`,
    what the decoder's one-pass kernel evaluates);
``residual (2, rows, cols)``
    what the coarse part misses, only where it misses by more than
    ``tolerance_px``, rounded to ``step_px``; elsewhere 0. The fields the
    registrations make are smooth almost everywhere and have jumps and kinks
    at occlusion edges, fold repairs and the landmarks' hull, which no
    smooth coarse field holds: there the residual does, and being mostly 0
    it compresses to little (measured in ``schemas/registration.md``).

Decoding: ``w_hat = identity + B_rows N B_cols' * step + residual * step``.

Bound, for any field, per component (x and y):
``|w_hat - w| <= max(tolerance_px, step_px / 2)`` = 1/16 px by default,
after positions further than :data:`MARGIN_PX` outside the image are
clamped to that margin (every resampling and composition sees them alike:
beyond the edge there is nothing, or the replicated edge).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..errors import ParameterError
from ..geometry.raster import FixedPointRangeError

#: Node spacing, px (odd, as the first layout's ``cv2.resize`` decoding needed).
DEFAULT_FACTOR = 9
#: Fixed-point step of nodes and residual, px (int16: +-2047 px).
DEFAULT_STEP_PX = 1.0 / 16.0
#: Largest error left without a residual, px.
DEFAULT_TOLERANCE_PX = 1.0 / 16.0
#: Positions are clamped to this far outside the image, px.
MARGIN_PX = 16.0
_INT16_MAX = 32767


def node_count(n: int, factor: int) -> int:
    """Nodes along an axis of ``n`` pixels: the last at or beyond pixel ``n - 1``."""
    return int(np.ceil(max(n - 1, 0) / factor)) + 1


def _check_factor(factor: int) -> int:
    if int(factor) != factor or factor < 1 or factor % 2 == 0:
        raise ParameterError(f"warp encoding: factor must be an odd integer >= 1, got {factor!r}")
    return int(factor)


@lru_cache(maxsize=16)
def basis(n: int, factor: int) -> np.ndarray:
    """``(n, m)`` float64: pixel ``p``'s weight on node ``j`` along one axis,
    the linear hat the decoder uses: with ``j0 = min(p // factor, m - 2)``,
    ``1 - t`` on ``j0`` and ``t = p / factor - j0`` on ``j0 + 1``."""
    m = node_count(n, factor)
    weights = np.zeros((n, m))
    if m == 1:
        weights[:, 0] = 1.0
        return weights
    p = np.arange(n)
    j0 = np.minimum(p // factor, m - 2)
    t = (p - j0 * factor) / factor
    weights[p, j0] = 1.0 - t
    weights[p, j0 + 1] += t
    return weights


@lru_cache(maxsize=16)
def _fit(n: int, factor: int):
    """Least squares along one axis: sparse ``B'`` and the tridiagonal ``B'B``
    (upper form of ``scipy.linalg.solveh_banded``)."""
    from scipy import sparse
    weights = basis(n, factor)
    gram = weights.T @ weights
    upper = np.zeros((2, len(gram)))
    upper[0, 1:], upper[1] = np.diagonal(gram, 1), np.diagonal(gram)
    return sparse.csr_matrix(weights.T.astype(np.float32)), upper


def fit_nodes(displacement: np.ndarray, factor: int = DEFAULT_FACTOR) -> np.ndarray:
    """Least-squares coarse nodes of a displacement field.

    Parameters
    ----------
    displacement : (rows, cols, 2) float
        px.
    factor : int, odd
        Node spacing, px.

    Returns
    -------
    (node_count(rows), node_count(cols), 2) float32
        px.
    """
    from scipy.linalg import solveh_banded
    factor = _check_factor(factor)
    rows, cols = displacement.shape[:2]
    (bt_r, gram_r), (bt_c, gram_c) = _fit(rows, factor), _fit(cols, factor)
    nodes = []
    for k in range(2):
        projected = bt_r @ np.ascontiguousarray(displacement[..., k], np.float32)  # Br' D
        projected = bt_c @ np.ascontiguousarray(projected.T)                     # Bc' D' Br
        half = solveh_banded(gram_c, projected, check_finite=False)
        nodes.append(solveh_banded(gram_r, np.ascontiguousarray(half.T), check_finite=False))
    return np.ascontiguousarray(np.stack(nodes, axis=-1), dtype=np.float32)


def _identity_added(field: np.ndarray, sign: float = 1.0) -> np.ndarray:
    """``field + sign * identity``, in place."""
    rows, cols = field.shape[:2]
    field[..., 0] += np.float32(sign) * np.arange(cols, dtype=np.float32)[None, :]
    field[..., 1] += np.float32(sign) * np.arange(rows, dtype=np.float32)[:, None]
    return field


def _codes(values: np.ndarray, step_px: float, label: str) -> np.ndarray:
    """int16 codes of ``values`` (px) in steps of ``step_px``, or a one-line
    error naming the first value that has none: ``rint(NaN)`` passes a
    ``max() > limit`` test, and casting it, or anything past int16, is
    undefined behaviour (the code would depend on the machine)."""
    codes = np.rint(values / np.float32(step_px))
    ok = np.abs(codes) <= _INT16_MAX  # False for NaN
    if not ok.all():
        where = tuple(int(i) for i in np.unravel_index(int(np.argmin(ok)), ok.shape))
        raise FixedPointRangeError(
            f"warp encoding: {label}{list(where)} = {float(values[where])!r} px is outside "
            f"the storable range +-{_INT16_MAX * step_px:g} px ({_INT16_MAX} steps of "
            f"{step_px} px); nothing was written")
    return codes.astype(np.int16)


def encode_warp(warp: np.ndarray, factor: int = DEFAULT_FACTOR,
                tolerance_px: float = DEFAULT_TOLERANCE_PX,
                step_px: float = DEFAULT_STEP_PX) -> tuple[np.ndarray, np.ndarray]:
    """A warp as int16 coarse nodes and residual (see the module docstring).

    Parameters
    ----------
    warp : (rows, cols, 2) float
        Positions ``(x, y)`` px over the target's pixels; finite.
    factor : int, odd
        Node spacing, px.
    tolerance_px : float
        Errors up to this are left to the coarse part.
    step_px : float
        Fixed-point step, px.

    Returns
    -------
    nodes : (node_count(rows), node_count(cols), 2) int16
        Coarse displacement in ``step_px``.
    residual : (2, rows, cols) int16
        x and y planes in ``step_px``; 0 where the coarse part is within
        ``tolerance_px``.
    """
    warp = np.asarray(warp, np.float32)
    if warp.ndim != 3 or warp.shape[2] != 2:
        raise ParameterError(f"encode_warp: expected a (rows, cols, 2) warp, got {warp.shape}")
    if not np.isfinite(warp).all():
        raise ParameterError("encode_warp: the warp holds non-finite positions")
    rows, cols = warp.shape[:2]
    clamped = np.empty_like(warp)
    for k, n in enumerate((cols, rows)):
        np.clip(warp[..., k], -MARGIN_PX, n - 1 + MARGIN_PX, out=clamped[..., k])
    displacement = _identity_added(clamped, -1.0)
    nodes = _codes(fit_nodes(displacement, factor), step_px, "nodes")
    # The residual is what the decoder itself misses: encoding and decoding
    # share one interpolation.
    coarse = decode_planes(nodes, None, (rows, cols), factor, step_px, identity=False)
    missed = displacement - np.stack(coarse, axis=-1)
    missed[np.abs(missed) <= tolerance_px] = 0.0
    return nodes, _codes(np.moveaxis(missed, -1, 0), step_px, "residual")


def decode_warp(nodes: np.ndarray, residual: np.ndarray | None, shape: tuple[int, int],
                factor: int = DEFAULT_FACTOR, step_px: float = DEFAULT_STEP_PX) -> np.ndarray:
    """The warp from :func:`encode_warp`'s arrays.

    Parameters
    ----------
    nodes : (node_count(rows), node_count(cols), 2) int16
    residual : (2, rows, cols) int16, or None (the coarse part alone)
    shape : (rows, cols)
    factor, step_px
        As encoded.

    Returns
    -------
    (rows, cols, 2) float32
        Positions ``(x, y)`` px, within ``max(tolerance_px, step_px / 2)``
        of the (margin-clamped) encoded warp.
    """
    return np.stack(decode_planes(nodes, residual, shape, factor, step_px), axis=-1)


def decode_planes(nodes: np.ndarray, residual: np.ndarray | None, shape: tuple[int, int],
                  factor: int = DEFAULT_FACTOR, step_px: float = DEFAULT_STEP_PX, *,
                  identity: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`decode_warp` as its ``x`` and ``y`` planes, each ``(rows, cols)``
    float32 px and C-contiguous (what ``cv2.remap`` takes without a copy);
    with ``identity=False`` the displacement's planes."""
    factor = _check_factor(factor)
    rows, cols = int(shape[0]), int(shape[1])
    expected = (node_count(rows, factor), node_count(cols, factor), 2)
    if tuple(nodes.shape) != expected:
        raise ParameterError(f"decode_warp: nodes of shape {tuple(nodes.shape)} do not encode "
                             f"a {rows}x{cols} warp at factor {factor} (expected {expected})")
    residual = np.zeros((2, 0, 0), np.int16) if residual is None else \
        np.ascontiguousarray(residual, np.int16)
    if residual.size and residual.shape != (2, rows, cols):
        raise ParameterError(f"decode_warp: a residual of shape {residual.shape} for a "
                             f"{rows}x{cols} warp (expected (2, {rows}, {cols}))")
    from ._resample import decode_kernel
    x, y = np.empty((rows, cols), np.float32), np.empty((rows, cols), np.float32)
    decode_kernel(np.ascontiguousarray(nodes, np.int16), residual, float(step_px), factor,
                  bool(identity), x, y)
    return x, y


def error_bound_px(tolerance_px: float = DEFAULT_TOLERANCE_PX,
                   step_px: float = DEFAULT_STEP_PX) -> float:
    """The maximum error of a decoded warp per component, px."""
    return max(float(tolerance_px), float(step_px) / 2)
