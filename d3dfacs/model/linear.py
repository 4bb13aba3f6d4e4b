"""The linear PCA model of eqs. 3-4: ``x = mean + Pᵀ b`` and ``b = P (x - mean)``.

``P`` is stored as the rows of ``components`` (``k x d``). A mesh of ``n``
vertices is the vector ``d = 3n`` of its ``(n, 3)`` array in C order
(``x0 y0 z0 x1 ...``), in millimetres; a texture is its flattened samples.
The morphable model (:mod:`d3dfacs.model.morphable`) holds one for shape
and one for texture.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..geometry.pca import PCAResult

__all__ = ["LinearModel"]


@dataclass(frozen=True)
class LinearModel:
    """A PCA model ``x = mean + componentsᵀ b`` (eq. 3).

    Parameters
    ----------
    mean : (d,) float array
    components : (k, d) float array
        Orthonormal rows (the eigenvectors, columns of the paper's ``P``),
        by decreasing eigenvalue.
    eigenvalues : (k,) float array
        Variance of the training data along each component (data units²).
    total_variance : float, optional
        Trace of the training covariance, for the share of variance each
        component explains; defaults to ``eigenvalues.sum()``.
    """

    mean: np.ndarray
    components: np.ndarray
    eigenvalues: np.ndarray
    total_variance: float | None = None

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=np.float64).reshape(-1)
        components = np.asarray(self.components)
        if components.dtype.kind != "f":
            components = components.astype(np.float64)
        eigenvalues = np.asarray(self.eigenvalues, dtype=np.float64).reshape(-1)
        if components.ndim != 2 or components.shape[1] != mean.shape[0]:
            raise ParameterError(f"components must be (k, {mean.shape[0]}), got "
                                 f"{components.shape}")
        if eigenvalues.shape != (components.shape[0],):
            raise ParameterError(f"eigenvalues must be ({components.shape[0]},), got "
                                 f"{eigenvalues.shape}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "components", components)
        object.__setattr__(self, "eigenvalues", eigenvalues)
        if self.total_variance is None:
            object.__setattr__(self, "total_variance", float(eigenvalues.sum()))

    @classmethod
    def from_pca(cls, result: PCAResult) -> "LinearModel":
        return cls(result.mean, result.components, result.eigenvalues, result.total_variance)

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def dimension(self) -> int:
        return int(self.mean.shape[0])

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviation along each component, ``sqrt(eigenvalues)``."""
        return np.sqrt(np.clip(self.eigenvalues, 0, None))

    @property
    def variance_explained(self) -> np.ndarray:
        """(k,) share of the training variance along each component."""
        total = self.total_variance or 1.0
        return self.eigenvalues / total

    @property
    def cumulative_variance(self) -> np.ndarray:
        """(k,) share explained by the first 1, 2, ..., k components."""
        return np.cumsum(self.variance_explained)

    def truncate(self, k: int) -> "LinearModel":
        """The model with only its first ``k`` components."""
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"k must be in 1..{self.n_components}, got {k}")
        return LinearModel(self.mean, self.components[:k], self.eigenvalues[:k],
                           self.total_variance)

    def _flat(self, x: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
        x = np.asarray(x, dtype=np.float64)
        if x.size % self.dimension or x.size == 0:
            raise ParameterError(f"{what} of shape {x.shape} does not hold vectors of "
                                 f"length {self.dimension}")
        single = x.size == self.dimension
        return x.reshape(-1, self.dimension), single

    def project(self, x: np.ndarray) -> np.ndarray:
        """Eq. 4: ``b = P (x - mean)``.

        Parameters
        ----------
        x : (d,) or (m, d) array, or any array of ``d`` or ``m * d`` values
            (for example an ``(n, 3)`` mesh or ``(m, n, 3)`` meshes).

        Returns
        -------
        (k,) or (m, k) float64
        """
        flat, single = self._flat(x, "x")
        b = self.project_rows(flat)
        return b[0] if single else b

    def project_rows(self, rows: np.ndarray) -> np.ndarray:
        """Eq. 4 for an ``(m, d)`` array: ``(m, k)`` float64, never squeezed."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.dimension:
            raise ParameterError(f"rows must be (m, {self.dimension}), got {rows.shape}")
        # The product runs in the components' precision (float32 for built
        # models): converting k x d components on every call would cost more
        # than the product, and float32 keeps ~1e-5 mm on faces.
        centred = (rows - self.mean).astype(self.components.dtype, copy=False)
        return (centred @ self.components.T).astype(np.float64)

    def reconstruct(self, b: np.ndarray) -> np.ndarray:
        """Eq. 3: ``x = mean + Pᵀ b``.

        Parameters
        ----------
        b : (k',) or (m, k') array with ``k' <= k``
            Missing trailing parameters count as zero.

        Returns
        -------
        (d,) or (m, d) float64
        """
        b = np.asarray(b, dtype=np.float64)
        single = b.ndim == 1
        if b.ndim not in (1, 2) or b.shape[-1] > self.n_components:
            raise ParameterError(f"b must be (m, k<= {self.n_components}), got {b.shape}")
        b = np.atleast_2d(b)
        x = self.mean + (b.astype(self.components.dtype, copy=False)
                         @ self.components[:b.shape[1]])
        return x[0] if single else x
