"""PCA of rows with missing entries by expectation-maximisation (EM-PCA).

A texture sample misses the pixels (or mesh vertices) its scan did not
cover; filling them first (nearest covered pixel, a smooth membrane) and
then running an ordinary PCA makes the fill part of the data, so the
components learn the fill's streaks rather than the face. EM-PCA treats
those entries as unknowns (Roweis 1998; Tipping & Bishop 1999):

1. start from the per-coordinate mean of the observed entries;
2. E-step: for each row, the latent parameters ``b`` given only its
   observed entries (the probabilistic-PCA posterior mean,
   ``(P_o P_oᵀ + σ² Λ⁻¹) b = P_o (x_o - μ_o)``), and the missing entries
   imputed as ``μ + Pᵀ b``;
3. M-step: an ordinary (streaming) PCA of the completed rows;

repeated until the imputed entries stop moving. Observed entries are never
changed. Memory stays one block plus a scratch copy of the completed rows
on disk (float32), so it scales like :func:`d3dfacs.geometry.pca.streaming_pca`.
"""
from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError
from .pca import PCAResult, iter_blocks, streaming_pca

__all__ = ["MissingPCAResult", "em_pca", "impute_rows", "missing_flags"]

log = logging.getLogger(__name__)


@dataclass
class MissingPCAResult:
    """An EM-PCA fit.

    Attributes
    ----------
    pca : PCAResult
        The PCA of the completed rows at the last iteration.
    n_iter : int
        EM iterations run (M-steps).
    changes : list of float
        RMS change of the imputed entries at each E-step after the first
        (data units): the convergence record.
    missing_share : float
        Share of all entries that were missing.
    """

    pca: PCAResult
    n_iter: int
    changes: list = field(default_factory=list)
    missing_share: float = 0.0


def missing_flags(missing: np.ndarray, n_rows: int, d: int) -> np.ndarray:
    """``(n_rows, d)`` bool flags from a block of missing flags.

    ``missing`` may flag every value, or one flag per group of ``c``
    consecutive values (a vertex's or a pixel's ``c`` colour channels: a
    ``(b, n_vertices)`` flag for ``(b, n_vertices, 3)`` colours).
    """
    flags = np.asarray(missing, bool).reshape(n_rows, -1)
    m = flags.shape[1]
    if m == d:
        return flags
    if m == 0 or d % m:
        raise ParameterError(f"missing flags have {m} values per row, which does not divide "
                             f"the rows' {d}")
    return np.repeat(flags, d // m, axis=1)


def impute_rows(rows: np.ndarray, missing: np.ndarray, pca: PCAResult | None,
                mean: np.ndarray) -> np.ndarray:
    """Rows with their missing entries replaced by the model's reconstruction.

    Parameters
    ----------
    rows : (b, d) float array
        Missing entries may hold anything (they are not read).
    missing : (b, d) bool
    pca : PCAResult or None
        The current model; None imputes ``mean``.
    mean : (d,) float array
        Used with ``pca=None`` (the observed-entry mean of the first step).

    Returns
    -------
    (b, d) float64
        Observed entries unchanged; missing ones ``μ + Pᵀ b`` with ``b`` the
        probabilistic-PCA posterior mean given the observed entries. The
        ``σ² Λ⁻¹`` term (σ² the variance outside the kept components) shrinks
        ``b`` towards 0 for a row that observes too little to pin a
        component down, instead of extrapolating wildly.
    """
    rows = np.asarray(rows, np.float64)
    if pca is None or pca.n_components == 0:
        centre = mean if pca is None else pca.mean
        return np.where(missing, centre[None, :], rows)
    P = np.asarray(pca.components, np.float64)
    k, d = P.shape
    rest = max(pca.total_variance - float(pca.eigenvalues.sum()), 0.0)
    sigma2 = rest / max(d - k, 1)
    prior = np.diag(sigma2 / np.maximum(pca.eigenvalues, 1e-12))
    centred = np.where(missing, 0.0, rows - pca.mean[None, :])
    rhs = centred @ P.T                                       # P_o x_o, (b, k)
    out = rows.copy()
    for i in np.flatnonzero(missing.any(axis=1)):
        gone = missing[i]
        Pm = P[:, gone]
        gram = np.eye(k) - Pm @ Pm.T + prior                  # P_o P_oᵀ + σ²Λ⁻¹ (P orthonormal)
        b = np.linalg.lstsq(gram, rhs[i], rcond=None)[0]
        out[i, gone] = pca.mean[gone] + b @ Pm
    return out


def _observed_mean(reader, missing_reader) -> tuple[np.ndarray, int, int, int]:
    """Per-coordinate mean of the observed entries, rows, d, missing count."""
    total = count = None
    n = n_missing = 0
    for block, gone in zip(reader(), missing_reader()):
        rows = np.asarray(block, np.float64).reshape(len(block), -1)
        flags = missing_flags(gone, len(rows), rows.shape[1])
        if total is None:
            total, count = np.zeros(rows.shape[1]), np.zeros(rows.shape[1])
        total += np.where(flags, 0.0, rows).sum(axis=0)
        count += (~flags).sum(axis=0)
        n += len(rows)
        n_missing += int(flags.sum())
    if total is None:
        raise ParameterError("em_pca: no rows")
    mean = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    if (count == 0).any() and (count > 0).any():
        # A coordinate no row observes: nothing to learn it from; the mean
        # of the observed coordinates is the least surprising value.
        mean[count == 0] = mean[count > 0].mean()
    return mean, n, total.shape[0], n_missing


def em_pca(blocks, missing, *, n_components: int | None = None,
           variance_kept: float | None = None, n_em: int = 8, tol: float = 0.05,
           block_size: int = 256, scratch: str | None = None, on_block=None,
           **pca_options) -> MissingPCAResult:
    """PCA of rows whose ``missing`` entries are unknown (EM-PCA).

    Parameters
    ----------
    blocks : callable or array-like
        Rows, read as :func:`d3dfacs.geometry.pca.iter_blocks` reads them
        (each block flattened to ``(b, d)``).
    missing : callable or array-like
        Bool flags in blocks aligned with ``blocks``: per value, or per
        group of consecutive values (see :func:`missing_flags`).
    n_components, variance_kept
        As :func:`~d3dfacs.geometry.pca.streaming_pca`, at every M-step.
    n_em : int
        Most EM iterations (M-steps).
    tol : float
        Stop once the RMS change of the imputed entries falls below this
        (data units; for 8-bit colours 0.05 grey level).
    scratch : str, optional
        Folder for the completed rows' float32 scratch file (default: the
        system's temporary folder); removed on return.
    on_block : callable, optional
        ``on_block(done, None)`` after every block read, over all passes.
    **pca_options
        Further options of :func:`~d3dfacs.geometry.pca.streaming_pca`
        (``method``, ``seed``, ``max_components``, ``dtype``).

    Returns
    -------
    MissingPCAResult
        Without any missing entry this is one ordinary PCA.
    """
    if n_em < 1:
        raise ParameterError(f"n_em must be >= 1, got {n_em}")
    done = [0]  # blocks read over every pass, for on_block
    reader = _counted(iter_blocks(blocks, block_size), on_block, done)
    missing_reader = iter_blocks(missing, block_size)
    mean, n, d, n_missing = _observed_mean(reader, missing_reader)
    options = dict(pca_options, n_components=n_components, variance_kept=variance_kept,
                   block_size=block_size)
    if n_missing == 0:
        return MissingPCAResult(streaming_pca(reader, **options), 1, [], 0.0)
    with tempfile.TemporaryDirectory(prefix="d3dfacs-empca-", dir=scratch) as folder:
        completed = np.lib.format.open_memmap(f"{folder}/completed.npy", mode="w+",
                                              dtype=np.float32, shape=(n, d))
        pca, changes, m_steps = None, [], 0
        while m_steps < n_em:
            change = _e_step(reader, missing_reader, completed, pca, mean, first=pca is None)
            if change is not None:
                changes.append(change)
                log.info("EM-PCA iteration %d: imputed entries moved %.4g RMS", m_steps, change)
                if change < tol:
                    break
            pca = streaming_pca(_counted(_sized(completed, block_size), on_block, done), **options)
            m_steps += 1
    return MissingPCAResult(pca, m_steps, changes, n_missing / (n * d))


def _e_step(reader, missing_reader, completed, pca, mean, *, first: bool) -> float | None:
    """Impute every row into ``completed``; the RMS change of the imputed
    entries since the last E-step (None at the first)."""
    start, moved, count = 0, 0.0, 0
    for block, gone in zip(reader(), missing_reader()):
        rows = np.asarray(block, np.float64).reshape(len(block), -1)
        flags = missing_flags(gone, len(rows), rows.shape[1])
        filled = impute_rows(rows, flags, pca, mean)
        stop = start + len(rows)
        if not first:
            moved += float(np.sum((filled[flags] - completed[start:stop][flags]) ** 2))
            count += int(flags.sum())
        completed[start:stop] = filled
        start = stop
    return None if first else float(np.sqrt(moved / max(count, 1)))


def _sized(rows: np.ndarray, block_size: int):
    """:func:`iter_blocks` over ``rows`` telling its size (for ``method="auto"``)."""
    reader = iter_blocks(rows, block_size)
    reader.n_rows = int(rows.shape[0])
    reader.n_blocks = -(-reader.n_rows // int(block_size))
    return reader


def _counted(reader, on_block, done: list):
    """``reader`` calling ``on_block(done[0], None)`` after each block; ``done``
    is shared by every reader of one fit, so the count runs over all passes."""
    if on_block is None:
        return reader

    def blocks():
        for block in reader():
            yield block
            done[0] += 1
            on_block(done[0], None)
    for name in ("n_blocks", "n_rows"):
        if hasattr(reader, name):
            setattr(blocks, name, getattr(reader, name))
    return blocks
