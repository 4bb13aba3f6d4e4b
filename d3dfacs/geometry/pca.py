"""The package's one principal component analysis: exact in memory
(:func:`dense_pca`) or streaming blocks of rows (:func:`streaming_pca`).

The full D3DFACS corpus is ~47K frames x 90K coordinates: 17 GB as float32,
twice that as float64, so the PCA models of the paper's eq. 3 are built
from blocks read one at a time (from a Zarr array on disk, typically).
Three methods are offered; all keep memory at ``O(block x d + k x d)``
except ``"gram"``, which also holds the ``n x n`` Gram matrix.

``"randomized"`` (the default for more than ``GRAM_MAX_SAMPLES`` rows)
    Subspace iteration on the covariance ``C = Xcᵀ Xc`` (Halko, Martinsson
    & Tropp 2011, Alg. 4.4, run on the ``d``-side so that nothing grows
    with the number of rows): pass 1 computes the mean together with
    ``C Ω`` for a Gaussian ``Ω`` (``d x l``) using a provisional centre
    and an exact rank-one correction; each further pass computes
    ``Z = C Q = Σ_b Xc_bᵀ (Xc_b Q)`` and re-orthonormalises. The last pass
    ends with a Rayleigh-Ritz step on ``Qᵀ C Q``. ``1 + n_iter`` passes
    over the data (8 by default), all products in ``dtype`` (float32 by default) and
    accumulated in float64.
``"gram"``
    Exact: the ``n x n`` Gram matrix ``Xc Xcᵀ`` accumulated block pair by
    block pair in float64, its eigendecomposition, then one pass for the
    components.
    Reads blocks ``O(n_blocks²)`` times, so only for small ``n``.
``"incremental"``
    :class:`sklearn.decomposition.IncrementalPCA` fed by ``partial_fit``
    (Ross et al. 2008); one pass, but an SVD of ``(k + b) x d`` per block.

:func:`dense_pca` is the exact in-memory path (an SVD), with the same
result type and conventions; ``benchmarks/bench_model.py`` measures the
streaming methods against each other and against an in-memory
``numpy.linalg.svd``.
"""
from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from ..errors import ParameterError

__all__ = ["PCAResult", "streaming_pca", "iter_blocks", "dense_pca", "components_for_variance",
           "block_reads", "GRAM_MAX_SAMPLES", "METHODS"]

Blocks = Callable[[], Iterator[np.ndarray]]
#: ``on_block(done, total)``: after each block read; ``total`` None until known.
OnBlock = Callable[[int, "int | None"], None]
METHODS = ("auto", "gram", "randomized", "incremental")
# Above this many rows "auto" switches from the exact Gram method (n² memory,
# n_blocks² reads) to randomized subspace iteration.
GRAM_MAX_SAMPLES = 1024


def iter_blocks(source, block_size: int = 256) -> Blocks:
    """A re-iterable block reader over an array-like of rows (or frames).

    Parameters
    ----------
    source : numpy array, zarr array or callable
        Anything sliceable along its first axis (``source[i:j]``), such as a
        Zarr array on disk. A callable is returned unchanged: it must
        return a fresh iterator of blocks each time it is called.
    block_size : int
        Rows per block. For a Zarr array, a multiple of its chunk length
        avoids decoding chunks twice.

    Returns
    -------
    callable
        ``blocks()`` yields ``source[i:i + block_size]`` as numpy arrays.
    """
    if callable(source):
        return source
    if int(block_size) < 1:
        raise ParameterError(f"block_size must be >= 1, got {block_size}")
    if not hasattr(source, "shape") or not hasattr(source, "__getitem__"):
        source = np.asarray(source)
    n = int(source.shape[0])
    block_size = int(block_size)

    def blocks() -> Iterator[np.ndarray]:
        for start in range(0, n, block_size):
            yield np.asarray(source[start:start + block_size])

    return blocks


def concatenated_blocks(sources, block_size: int = 256) -> Blocks:
    """:func:`iter_blocks` over several arrays' rows, one array after another.

    Parameters
    ----------
    sources : sequence of numpy or zarr arrays
        Each sliceable along its first axis (e.g. one sequence's frames).
    block_size : int
        Rows per block; a block never spans two arrays.
    """
    readers = [iter_blocks(source, block_size) for source in sources]

    def blocks() -> Iterator[np.ndarray]:
        for reader in readers:
            yield from reader()
    sizes = [_block_count(source, block_size) for source in sources]
    if all(size is not None for size in sizes):
        # Known without reading (shapes), for progress totals and "auto".
        blocks.n_blocks = sum(n for n, _ in sizes)
        blocks.n_rows = sum(rows for _, rows in sizes)
    return blocks


def _block_count(source, block_size: int) -> tuple[int, int] | None:
    """``(blocks, rows)`` of :func:`iter_blocks` over ``source``, from its
    shape (or a reader's ``n_blocks``/``n_rows``); None if only reading tells."""
    if callable(source):
        n_blocks, n_rows = getattr(source, "n_blocks", None), getattr(source, "n_rows", None)
        return None if n_blocks is None or n_rows is None else (int(n_blocks), int(n_rows))
    rows = int(source.shape[0]) if hasattr(source, "shape") else len(source)
    return -(-rows // int(block_size)), rows


def block_reads(method: str, n_blocks: int, n_iter: int = 7) -> int:
    """Blocks :func:`streaming_pca` reads with ``method`` over ``n_blocks``
    blocks (the total its ``on_block`` progress counts to, less a counting
    pass of ``"auto"`` over a reader of unknown length).

    ``"randomized"`` reads every block ``1 + max(n_iter, 1)`` times; ``"gram"``
    three times plus once per block pair row (``n_blocks²``); ``"incremental"`` once.
    """
    if method == "randomized":
        return n_blocks * (1 + max(int(n_iter), 1))
    if method == "gram":
        return 3 * n_blocks + n_blocks * n_blocks
    return n_blocks


class _CountedBlocks:
    """A block reader that reports every block read to ``on_block(done, total)``."""

    def __init__(self, blocks: Blocks, n_blocks: int | None, on_block: OnBlock):
        self._blocks, self.n_blocks, self._on_block = blocks, n_blocks, on_block
        self.done, self.total = 0, None
        self._plan = None

    def plan(self, method: str, n_iter: int) -> None:
        """Reads still to come are ``method``'s (after any counting pass so far)."""
        self._plan = (method, n_iter, self.done)
        self._set_total()

    def _set_total(self) -> None:
        if self._plan is not None and self.n_blocks is not None:
            method, n_iter, before = self._plan
            self.total = before + block_reads(method, self.n_blocks, n_iter)

    def __call__(self) -> Iterator[np.ndarray]:
        seen = 0
        for block in self._blocks():
            seen += 1
            self.done += 1
            self._on_block(self.done, self.total)
            yield block
        if self.n_blocks is None:  # one whole pass tells the count
            self.n_blocks = seen
            self._set_total()
            if self.total is not None:  # say it now: a one-pass method ends here
                self._on_block(self.done, self.total)


@dataclass
class PCAResult:
    """A PCA basis (the paper's eq. 3 ``x = mean + Pᵀ b`` with P's rows here).

    Attributes
    ----------
    mean : (d,) float64
    components : (k, d) float array
        Orthonormal rows, ordered by decreasing eigenvalue; each row's
        largest-magnitude entry is positive (a deterministic sign).
    eigenvalues : (k,) float64
        Variance along each component (``ddof=1``), in data units squared.
    explained_variance_ratio : (k,) float64
        ``eigenvalues / total_variance``.
    n_samples : int
    total_variance : float
        Sum of the per-coordinate variances (``ddof=1``): the trace of the
        covariance, known exactly even when only ``k`` components were kept.
    method : str
    """

    mean: np.ndarray
    components: np.ndarray
    eigenvalues: np.ndarray
    explained_variance_ratio: np.ndarray
    n_samples: int
    total_variance: float
    method: str

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])


def components_for_variance(ratio: np.ndarray, variance_kept: float) -> int:
    """Fewest leading components whose ratios sum to at least ``variance_kept``."""
    cumulative = np.cumsum(ratio)
    k = int(np.searchsorted(cumulative, variance_kept - 1e-12) + 1)
    return min(k, len(ratio))


def _flip_signs(components: np.ndarray) -> np.ndarray:
    rows = np.arange(components.shape[0])
    signs = np.sign(components[rows, np.argmax(np.abs(components), axis=1)])
    signs[signs == 0] = 1
    return components * signs[:, None].astype(components.dtype)


def _rows(block: np.ndarray, dtype) -> np.ndarray:
    block = np.asarray(block)
    return block.reshape(block.shape[0], -1).astype(dtype, copy=False)


def _finish(mean, components, eigenvalues, total_variance, n, method, n_components,
            variance_kept, dtype) -> PCAResult:
    # Directions with less variance than rounding the data to ``dtype`` adds
    # (a relative variance of ~eps²) are not components of the data.
    floor = max(eigenvalues.max(initial=0.0), 0.0) * 100 * np.finfo(dtype).eps ** 2
    keep = eigenvalues > floor
    components, eigenvalues = components[keep], eigenvalues[keep]
    ratio = eigenvalues / total_variance if total_variance > 0 else np.zeros_like(eigenvalues)
    k = len(eigenvalues)
    if n_components is not None:
        k = min(k, n_components)
    elif variance_kept is not None:
        k = components_for_variance(ratio, variance_kept)
        if ratio[:k].sum() < variance_kept - 1e-9:
            warnings.warn(f"the {k} components computed keep {ratio[:k].sum():.4f} of the "
                          f"variance, less than variance_kept={variance_kept}; raise "
                          "max_components", RuntimeWarning, stacklevel=3)
    components = _flip_signs(np.asarray(components[:k], dtype=np.float64)).astype(dtype)
    return PCAResult(mean=mean, components=components, eigenvalues=eigenvalues[:k],
                     explained_variance_ratio=ratio[:k], n_samples=int(n),
                     total_variance=float(total_variance), method=method)


def _mean_pass(blocks: Blocks) -> tuple[np.ndarray, int, float]:
    """Mean, count and total variance, with a provisional centre for accuracy."""
    centre = total = None
    n, sumsq = 0, 0.0
    for block in blocks():
        x = _rows(block, np.float64)
        if centre is None:
            centre = x.mean(axis=0)
            total = np.zeros_like(centre)
        x = x - centre
        total += x.sum(axis=0)
        sumsq += float(np.einsum("ij,ij->", x, x))
        n += x.shape[0]
    if centre is None:
        raise ParameterError("streaming_pca got no data (the block iterator was empty)")
    delta = total / n
    return centre + delta, n, sumsq - n * float(delta @ delta)


def _randomized(blocks, n_components, dtype, seed, n_iter, oversample):
    rng = np.random.default_rng(seed)
    centre = centre_t = total = z = omega = None
    n, sumsq = 0, 0.0
    for block in blocks():
        x = _rows(block, dtype)
        if centre is None:
            # A provisional centre (the first block's mean) keeps the float32
            # products well conditioned before the true mean is known.
            centre = x.astype(np.float64).mean(axis=0)
            centre_t = centre.astype(dtype)
            width = min(x.shape[1], n_components + oversample)
            omega = rng.standard_normal((x.shape[1], width)).astype(dtype)
            total = np.zeros(x.shape[1])
            z = np.zeros((x.shape[1], width))
        x = x - centre_t
        z += x.T @ (x @ omega)
        total += x.sum(axis=0, dtype=np.float64)
        # Row sums in dtype, total in float64: no float64 copy of the block.
        sumsq += float(np.einsum("ij,ij->i", x, x).sum(dtype=np.float64))
        n += x.shape[0]
    if centre is None:
        raise ParameterError("streaming_pca got no data (the block iterator was empty)")
    delta = total / n
    mean = centre + delta
    total_ss = sumsq - n * float(delta @ delta)
    # C Ω for the true centre: Xcᵀ Xc = Dᵀ D - n δ δᵀ with D = X - provisional centre.
    z -= n * np.outer(delta, delta @ omega.astype(np.float64))
    if n < 2:
        raise ParameterError("streaming_pca needs at least 2 samples")
    q, _ = np.linalg.qr(z)
    mean_t = mean.astype(dtype)
    for iteration in range(max(n_iter, 1)):
        q_t = q.astype(dtype)
        z = np.zeros_like(q)
        for block in blocks():
            x = _rows(block, dtype) - mean_t
            z += x.T @ (x @ q_t)
        if iteration < max(n_iter, 1) - 1:
            q, _ = np.linalg.qr(z)
    # Rayleigh-Ritz on the last basis: Qᵀ C Q = Qᵀ Z.
    h = q.T @ z
    theta, w = np.linalg.eigh((h + h.T) / 2)
    order = np.argsort(theta)[::-1]
    theta, w = theta[order], w[:, order]
    components = (q @ w).T[:min(n_components, q.shape[1])]
    eigenvalues = np.clip(theta[:components.shape[0]], 0, None) / (n - 1)
    return mean, components, eigenvalues, total_ss / (n - 1), n


def _gram(blocks, dtype):
    mean, n, total_ss = _mean_pass(blocks)
    if n < 2:
        raise ParameterError("streaming_pca needs at least 2 samples")
    if n > 4 * GRAM_MAX_SAMPLES:
        warnings.warn(f"method='gram' with {n} samples needs a {n}x{n} matrix and "
                      "reads the data n_blocks² times; 'randomized' is faster",
                      RuntimeWarning, stacklevel=3)
    gram = np.zeros((n, n))
    offsets = [0]
    for i, block_i in enumerate(blocks()):
        xi = _rows(block_i, np.float64) - mean
        a = offsets[-1]
        offsets.append(a + xi.shape[0])
        b = offsets[-1]
        start = a
        for block_j in itertools.islice(blocks(), i, None):
            xj = _rows(block_j, np.float64) - mean
            g = xi @ xj.T
            gram[a:b, start:start + xj.shape[0]] = g
            gram[start:start + xj.shape[0], a:b] = g.T
            start += xj.shape[0]
    lam, u = np.linalg.eigh(gram)
    order = np.argsort(lam)[::-1]
    lam, u = np.clip(lam[order], 0, None), u[:, order]
    rank = int(np.sum(lam > lam[0] * 100 * np.finfo(dtype).eps ** 2)) if lam[0] > 0 else 0
    lam, u = lam[:rank], u[:, :rank]
    components = np.zeros((rank, mean.shape[0]))
    for block, (a, b) in zip(blocks(), itertools.pairwise(offsets)):
        components += u[a:b].T @ (_rows(block, np.float64) - mean)
    components /= np.sqrt(lam)[:, None]
    return mean, components, lam / (n - 1), total_ss / (n - 1), n


def _incremental(blocks, n_components):
    from sklearn.decomposition import IncrementalPCA

    model = IncrementalPCA(n_components=n_components)
    pending: list[np.ndarray] = []
    rows = 0
    n = 0
    for block in blocks():
        x = _rows(block, np.float32)
        pending.append(x)
        rows += x.shape[0]
        # partial_fit needs at least n_components rows per call
        if rows >= n_components:
            model.partial_fit(np.concatenate(pending))
            n += rows
            pending, rows = [], 0
    if pending:
        tail = np.concatenate(pending)
        if n == 0:
            model = IncrementalPCA(n_components=min(n_components, tail.shape[0]))
        if tail.shape[0] >= model.n_components or n == 0:
            model.partial_fit(tail)
            n += tail.shape[0]
        else:
            raise ParameterError(f"incremental PCA: the last {tail.shape[0]} rows are fewer "
                                 f"than n_components={model.n_components}; use blocks of "
                                 "at least n_components rows")
    if n == 0:
        raise ParameterError("streaming_pca got no data (the block iterator was empty)")
    total = float(np.sum(model.var_)) * n / (n - 1)
    return (model.mean_.astype(np.float64), model.components_.astype(np.float64),
            model.explained_variance_.astype(np.float64), total, n)


def streaming_pca(blocks, *, n_components: int | None = None,
                  variance_kept: float | None = None, method: str = "auto",
                  dtype=np.float32, seed: int = 0, n_iter: int = 7, oversample: int = 10,
                  max_components: int = 256, block_size: int = 256,
                  on_block: OnBlock | None = None) -> PCAResult:
    """PCA of rows that arrive in blocks.

    Parameters
    ----------
    blocks : callable, or (n_samples, ...) array-like
        ``blocks()`` returns a fresh iterator of ``(b, ...)`` arrays each time
        it is called (each block is flattened to ``(b, d)`` rows; all blocks
        must flatten to the same ``d``). A numpy or Zarr array is read
        ``block_size`` rows at a time.
    n_components : int, optional
        Components to keep.
    variance_kept : float in (0, 1], optional
        Keep the fewest components explaining this share of the variance
        (used when ``n_components`` is None). With neither, every component
        computed is kept (all for ``"gram"``; ``max_components`` otherwise).
    method : {"auto", "gram", "randomized", "incremental"}
        ``"auto"`` is ``"gram"`` up to ``GRAM_MAX_SAMPLES`` rows, else
        ``"randomized"``; see the module docstring.
    dtype : numpy dtype
        Precision of the block products (float32 halves memory and roughly
        doubles speed; sums are accumulated in float64) and of the returned
        components.
    seed : int
        Seed of the random test matrix (``"randomized"``).
    n_iter : int
        Passes of subspace iteration after the first (``"randomized"``).
        Each pass shrinks the error of a component by about the ratio of
        the first discarded eigenvalue to its own. 7 matches the power
        iterations of sklearn's randomized PCA; on the weakly separated
        signal of ``benchmarks/bench_model.py`` (600 x 30K, the 40th
        eigenvalue 1.6x the noise bulk) 4 passes left 6.8° of principal
        angle, 6 left 1.2° and 8 left 0.23°.
    oversample : int
        Extra basis vectors beyond the components wanted (``"randomized"``).
    max_components : int
        Upper bound on the components computed when ``n_components`` is None.
    block_size : int
        Rows per block when ``blocks`` is an array.
    on_block : callable, optional
        Progress: ``on_block(done, total)`` after every block read, ``total``
        being :func:`block_reads` (None until the number of blocks is known:
        a reader without ``n_blocks`` tells it by one whole pass, and is
        called once more, with the same ``done``, when it does). A minute
        of PCA on the full corpus is otherwise silent.

    Returns
    -------
    PCAResult

    Raises
    ------
    ParameterError
        For a bad option, no data, or fewer than 2 samples.
    """
    if method not in METHODS:
        raise ParameterError(f"method must be one of {METHODS}, got {method!r}")
    if n_components is not None and int(n_components) < 1:
        raise ParameterError(f"n_components must be >= 1, got {n_components}")
    if variance_kept is not None and not 0 < variance_kept <= 1:
        raise ParameterError(f"variance_kept must be in (0, 1], got {variance_kept}")
    if n_iter < 0 or oversample < 0 or max_components < 1:
        raise ParameterError("n_iter and oversample must be >= 0 and max_components >= 1")
    known = _block_count(blocks, block_size)
    n_rows = None if known is None else known[1]
    blocks = iter_blocks(blocks, block_size)
    if on_block is not None:
        blocks = _CountedBlocks(blocks, None if known is None else known[0], on_block)
    if method == "auto":
        if n_rows is None:
            n_rows = sum(np.shape(b)[0] for b in blocks())
        method = "gram" if n_rows <= GRAM_MAX_SAMPLES else "randomized"
    if on_block is not None:
        blocks.plan(method, n_iter)
    wanted = int(n_components) if n_components is not None else int(max_components)
    if method == "gram":
        mean, comps, eig, total, n = _gram(blocks, dtype)
    elif method == "randomized":
        mean, comps, eig, total, n = _randomized(blocks, wanted, dtype, seed, n_iter, oversample)
    else:
        mean, comps, eig, total, n = _incremental(blocks, wanted)
    return _finish(mean, comps, eig, total, n, method,
                   None if n_components is None else int(n_components),
                   variance_kept, dtype)


def dense_pca(x: np.ndarray, *, n_components: int | None = None,
              variance_kept: float | None = None) -> PCAResult:
    """Exact PCA of an in-memory matrix by ``numpy.linalg.svd``.

    The in-memory path of the package's one PCA (the AAM's shape,
    appearance and combined models; the evaluation's leave-one-out models;
    the reference :func:`streaming_pca` is measured against): same
    :class:`PCAResult`, same sign convention and component selection.

    Parameters
    ----------
    x : (n_samples, ...) float array
        Flattened to ``(n_samples, d)``; copied to float64.
    n_components : int, optional
        Components to keep.
    variance_kept : float in (0, 1], optional
        Keep the fewest components explaining this share of the variance
        (used when ``n_components`` is None). With neither, every component
        above rounding is kept.
    """
    if n_components is not None and int(n_components) < 1:
        raise ParameterError(f"n_components must be >= 1, got {n_components}")
    if variance_kept is not None and not 0 < variance_kept <= 1:
        raise ParameterError(f"variance_kept must be in (0, 1], got {variance_kept}")
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(x.shape[0], -1)
    n = x.shape[0]
    if n < 2:
        raise ParameterError("dense_pca needs at least 2 samples")
    mean = x.mean(axis=0)
    xc = x - mean
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    eig = s ** 2 / (n - 1)
    total = float(np.einsum("ij,ij->", xc, xc)) / (n - 1)
    return _finish(mean, vt, eig, total, n, "dense",
                   None if n_components is None else int(n_components), variance_kept,
                   np.float64)
