"""The dynamic 3D morphable model: linear shape and texture models (eqs. 3-4).

After registration and Procrustes alignment (Section 4.3) every frame is a
mesh with the same vertices and faces, and every UV texture is in one
common frame. Two PCA models then describe them::

    X' = X_mean + P_X b_X        I' = I_mean + P_I b_I          (eq. 3)
    b_X = P_Xᵀ (X' - X_mean)     b_I = P_Iᵀ (I' - I_mean)       (eq. 4)

Here ``P`` is stored as the rows of ``components`` (``k x d``). A mesh of
``n`` vertices is the vector ``d = 3n`` of its ``(n, 3)`` array in C order
(``x0 y0 z0 x1 ...``), in millimetres.

Section 5 parameterises whole sequences with eq. 4 and re-synthesises them
with eq. 3 (:func:`parameterise_sequence`, :func:`resynthesise`,
:func:`resynthesis_report`). The paper's motivation, animating the model
from FACS codes, is :func:`learn_au_displacements` plus
:meth:`MorphableModel.synthesise`. Models persist in a Zarr v3 group (see
``schemas/model.md``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import ParameterError, SchemaError, StoreError
from ..facs import as_combo
from ..runtime.outdir import staged_files
from ..geometry.pca import PCAResult, streaming_pca

__all__ = ["LinearModel", "MorphableModel", "AUBasis", "build_model", "save_model",
           "load_model", "list_models", "parameterise_sequence", "resynthesise",
           "resynthesis_report", "learn_au_displacements", "export_textured_obj",
           "checkerboard", "model_texture_image", "texture_region", "texture_size",
           "uv_texture_samples", "MODEL_KIND", "SCHEMA_VERSION"]

MODEL_KIND = "d3dfacs.morphable_model"
SCHEMA_VERSION = 1


# -- linear models ------------------------------------------------------------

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


# -- AU basis -------------------------------------------------------------------

@dataclass(frozen=True)
class AUBasis:
    """Mean displacement of each action unit in shape-parameter space.

    Attributes
    ----------
    codes : (a,) int
        FACS numbers, ascending.
    displacements : (a, k) float64
        Peak-minus-neutral parameter change attributed to each AU.
    neutral : (k,) float64
        Mean neutral parameters (the base of synthesis).
    counts : (a,) int
        Training sequences in which each AU occurs.
    ridge : float
    residual_rms : float
        RMS over sequences and parameters of the least-squares residual.
    """

    codes: np.ndarray
    displacements: np.ndarray
    neutral: np.ndarray
    counts: np.ndarray
    ridge: float = 0.0
    residual_rms: float = float("nan")

    def __post_init__(self):
        object.__setattr__(self, "codes", np.asarray(self.codes, dtype=np.int64))
        object.__setattr__(self, "displacements",
                           np.asarray(self.displacements, dtype=np.float64))
        object.__setattr__(self, "neutral", np.asarray(self.neutral, dtype=np.float64))
        object.__setattr__(self, "counts", np.asarray(self.counts, dtype=np.int64))
        a, k = self.displacements.shape
        if self.codes.shape != (a,) or self.counts.shape != (a,) or self.neutral.shape != (k,):
            raise ParameterError("AUBasis arrays disagree in shape: codes "
                                 f"{self.codes.shape}, displacements {self.displacements.shape}, "
                                 f"neutral {self.neutral.shape}, counts {self.counts.shape}")

    def weights(self, facs, intensity: float | Mapping = 1.0) -> np.ndarray:
        """(a,) weight of each known AU for a FACS string.

        Parameters
        ----------
        facs : str, FacsCombo or iterable of codes
            Parsed with :func:`d3dfacs.facs.parse_facs`. Side and intensity
            letters (``L12``, ``12C``) are refused with a one-line error
            rather than dropped: the basis holds one symmetric displacement
            per AU, learned at the coded peak, so it can show neither a
            one-sided AU nor a FACS intensity; ``intensity`` scales an AU.
        intensity : float or mapping
            Scale of every AU, or ``{code: scale}`` (codes as int or str;
            AUs not listed get 1.0). 1.0 is the mean training peak.

        Raises
        ------
        ParameterError
            If an AU is not in the basis.
        """
        combo = as_combo(facs)
        lettered = [str(c) for c in combo if c.laterality or c.intensity]
        if lettered:
            raise ParameterError(
                f"{', '.join(lettered)} in {str(facs)!r}: the model holds one symmetric "
                f"displacement per AU, so it cannot honour a side or intensity letter; write "
                f"the bare code and scale it with intensity (--intensity)")
        index = {int(c): i for i, c in enumerate(self.codes)}
        unknown = [n for n in combo.numbers if n not in index]
        if unknown:
            raise ParameterError(
                f"AU {', '.join(map(str, unknown))} in {str(facs)!r} is not in the model's AU "
                f"basis (known: {'+'.join(map(str, self.codes.tolist())) or 'none'})")
        if isinstance(intensity, Mapping):
            scales = {int(str(key)): float(value) for key, value in intensity.items()}
            stray = sorted(set(scales) - set(combo.numbers))
            if stray:
                raise ParameterError(f"intensity given for AU {stray} not in {str(facs)!r}")
        else:
            scales = {n: float(intensity) for n in combo.numbers}
        w = np.zeros(len(self.codes))
        for n in combo.numbers:
            w[index[n]] = scales.get(n, 1.0)
        return w

    def parameters(self, facs, intensity: float | Mapping = 1.0) -> np.ndarray:
        """(k,) shape parameters: ``neutral + Σ weight_a displacement_a``."""
        return self.neutral + self.weights(facs, intensity) @ self.displacements


def learn_au_displacements(model: "MorphableModel | LinearModel", peak_params: np.ndarray,
                           neutral_params: np.ndarray, au_sets: Iterable, *,
                           ridge: float = 1e-3) -> AUBasis:
    """Learn each AU's displacement from FACS-coded peak frames.

    Solves the ridge least-squares problem ``min ||A D - (peak - neutral)||² +
    ridge ||D||²`` where ``A`` is the ``sequences x AUs`` multi-hot design
    matrix, so that combinations (``12+25``) share out their displacement
    among their AUs.

    Parameters
    ----------
    model : MorphableModel or LinearModel
        The shape model the parameters belong to (checked for ``k``).
    peak_params, neutral_params : (n_seq, k) float arrays
        Shape parameters (eq. 4) of each sequence's peak and neutral frames.
    au_sets : sequence of n_seq FACS strings or lists of codes
        The peak frame's coding of each sequence.
    ridge : float
        Tikhonov weight (in units of sequences); keeps AUs that always
        co-occur (a rank-deficient design) solvable.

    Returns
    -------
    AUBasis
    """
    shape = model.shape if isinstance(model, MorphableModel) else model
    peak = np.asarray(peak_params, dtype=np.float64)
    neutral = np.asarray(neutral_params, dtype=np.float64)
    if peak.ndim != 2 or peak.shape != neutral.shape:
        raise ParameterError(f"peak_params {peak.shape} and neutral_params {neutral.shape} "
                             "must both be (n_seq, k)")
    if peak.shape[1] != shape.n_components:
        raise ParameterError(f"parameters have k={peak.shape[1]} but the shape model has "
                             f"{shape.n_components} components")
    combos = [as_combo(s) for s in au_sets]
    if len(combos) != peak.shape[0]:
        raise ParameterError(f"{len(combos)} AU sets for {peak.shape[0]} sequences")
    if ridge < 0:
        raise ParameterError(f"ridge must be >= 0, got {ridge}")
    codes = np.array(sorted({n for c in combos for n in c.numbers}), dtype=np.int64)
    if codes.size == 0:
        raise ParameterError("au_sets hold no action units")
    column = {int(c): j for j, c in enumerate(codes)}
    design = np.zeros((len(combos), len(codes)))
    for i, combo in enumerate(combos):
        design[i, [column[n] for n in combo.numbers]] = 1.0
    target = peak - neutral
    gram = design.T @ design + ridge * np.eye(len(codes))
    displacements = np.linalg.solve(gram, design.T @ target)
    residual = target - design @ displacements
    return AUBasis(codes=codes, displacements=displacements, neutral=neutral.mean(axis=0),
                   counts=design.sum(axis=0).astype(np.int64), ridge=float(ridge),
                   residual_rms=float(np.sqrt(np.mean(residual ** 2))))


# -- the morphable model ----------------------------------------------------------

def _trained_on_frame(trained_on) -> pd.DataFrame:
    if trained_on is None:
        return pd.DataFrame({"sequence_id": pd.Series([], dtype=str),
                             "frame": pd.Series([], dtype=np.int64)})
    if isinstance(trained_on, pd.DataFrame):
        missing = {"sequence_id", "frame"} - set(trained_on.columns)
        if missing:
            raise ParameterError(f"trained_on lacks column(s) {sorted(missing)}")
        table = trained_on[["sequence_id", "frame"]]
    else:
        rows = list(trained_on)
        if rows and len(rows[0]) != 2:
            raise ParameterError("trained_on rows must be (sequence_id, frame) pairs")
        table = pd.DataFrame(rows, columns=["sequence_id", "frame"])
    return pd.DataFrame({"sequence_id": table["sequence_id"].astype(str).to_numpy(),
                         "frame": table["frame"].astype(np.int64).to_numpy()})


@dataclass(frozen=True, eq=False)
class MorphableModel:
    """Shape (and optionally texture) PCA models over one mesh topology.

    Parameters
    ----------
    name : str
        Key of the model in its Zarr group.
    shape : LinearModel
        Over ``d = 3 n_vertices`` coordinates in mm.
    texture : LinearModel or None
        Over the flattened texture: per-vertex colours ``(n_vertices, 3)`` or
        a UV image ``(rows, cols, 3)`` (see ``texture_shape``).
    faces : (f, 3) int32
        Triangles, 0-based, counter-clockwise from outside.
    uv_grid : (n_vertices, 2) float64
        The UV position (OBJ ``s, t``, t upward) each vertex was sampled at
        (the paper's Step 4).
    trained_on : DataFrame
        Columns ``sequence_id`` (str) and ``frame`` (int): one row per
        training sample.
    provenance : dict
        JSON-able: ``fingerprint``, ``params``, ``code_version`` and any more.
    texture_shape : tuple of int, optional
        Shape of one texture sample; defaults to ``(n_vertices, 3)``.
    au_basis : AUBasis, optional
        For :meth:`synthesise`.
    """

    name: str
    shape: LinearModel
    texture: LinearModel | None
    faces: np.ndarray
    uv_grid: np.ndarray
    trained_on: pd.DataFrame = field(default_factory=lambda: _trained_on_frame(None))
    provenance: dict = field(default_factory=dict)
    texture_shape: tuple | None = None
    au_basis: AUBasis | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ParameterError(f"model name must be a non-empty string without '/', "
                                 f"got {self.name!r}")
        faces = np.asarray(self.faces, dtype=np.int32)
        uv = np.asarray(self.uv_grid, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ParameterError(f"uv_grid must be (n_vertices, 2), got {uv.shape}")
        n = uv.shape[0]
        if self.shape.dimension != 3 * n:
            raise ParameterError(f"shape model has d={self.shape.dimension} but uv_grid has "
                                 f"{n} vertices (expected d = 3 x {n})")
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (
                faces.min() < 0 or faces.max() >= n)):
            raise ParameterError(f"faces must be (f, 3) indices into {n} vertices")
        texture_shape = self.texture_shape
        if self.texture is not None:
            texture_shape = tuple(int(s) for s in (texture_shape or (n, 3)))
            if int(np.prod(texture_shape)) != self.texture.dimension:
                raise ParameterError(f"texture_shape {texture_shape} does not match the "
                                     f"texture model's d={self.texture.dimension}")
        if self.au_basis is not None and \
                self.au_basis.displacements.shape[1] != self.shape.n_components:
            raise ParameterError("AU basis has k="
                                 f"{self.au_basis.displacements.shape[1]} but the shape "
                                 f"model has {self.shape.n_components} components")
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "uv_grid", uv)
        object.__setattr__(self, "trained_on", _trained_on_frame(self.trained_on))
        object.__setattr__(self, "texture_shape", texture_shape)
        object.__setattr__(self, "provenance", dict(self.provenance or {}))

    @property
    def n_vertices(self) -> int:
        return int(self.uv_grid.shape[0])

    def _mesh_batch(self, mesh: np.ndarray) -> tuple[np.ndarray, bool]:
        mesh = np.asarray(mesh)
        if mesh.shape[-2:] != (self.n_vertices, 3) or mesh.ndim not in (2, 3):
            raise ParameterError(f"mesh must be ({self.n_vertices}, 3) or (frames, "
                                 f"{self.n_vertices}, 3), got {mesh.shape}")
        return mesh, mesh.ndim == 2

    def project(self, mesh: np.ndarray) -> np.ndarray:
        """Shape parameters ``b_X`` (eq. 4) of an aligned mesh or meshes.

        Parameters
        ----------
        mesh : (n, 3) or (frames, n, 3) float array, mm
            In the model's (Procrustes-aligned) frame.

        Returns
        -------
        (k,) or (frames, k) float64
        """
        mesh, single = self._mesh_batch(mesh)
        b = self.shape.project_rows(mesh.reshape(-1, 3 * self.n_vertices))
        return b[0] if single else b

    def reconstruct(self, b_X: np.ndarray) -> np.ndarray:
        """Mesh(es) from shape parameters (eq. 3).

        Parameters
        ----------
        b_X : (k',) or (frames, k') float array, ``k' <= k``

        Returns
        -------
        (n, 3) or (frames, n, 3) float32, mm
        """
        b_X = np.asarray(b_X)
        x = self.shape.reconstruct(b_X).astype(np.float32)
        return x.reshape((self.n_vertices, 3) if b_X.ndim == 1 else (-1, self.n_vertices, 3))

    def _need_texture(self) -> LinearModel:
        if self.texture is None:
            raise ParameterError(f"model {self.name!r} has no texture model")
        return self.texture

    def project_texture(self, colours: np.ndarray) -> np.ndarray:
        """Texture parameters ``b_I`` (eq. 4) of one or more texture samples.

        Parameters
        ----------
        colours : ``texture_shape`` or (m, *texture_shape) float array

        Returns
        -------
        (k_I,) or (m, k_I) float64
        """
        texture = self._need_texture()
        colours = np.asarray(colours)
        single = colours.shape == self.texture_shape
        b = texture.project_rows(colours.reshape(-1, texture.dimension))
        return b[0] if single else b

    def reconstruct_texture(self, b_I: np.ndarray) -> np.ndarray:
        """Texture sample(s) ``texture_shape`` from parameters (eq. 3), float32."""
        texture = self._need_texture()
        b_I = np.asarray(b_I)
        x = texture.reconstruct(b_I).astype(np.float32)
        return x.reshape(self.texture_shape if b_I.ndim == 1 else (-1, *self.texture_shape))

    def truncate(self, k_shape: int, k_texture: int | None = None) -> "MorphableModel":
        """A copy keeping the first ``k_shape`` (and ``k_texture``) components.

        The AU basis, if any, is truncated with the shape model (its
        parameters are coordinates on the same orthonormal axes).
        """
        texture = self.texture
        if texture is not None and k_texture is not None:
            texture = texture.truncate(k_texture)
        basis = self.au_basis
        if basis is not None:
            basis = dataclasses.replace(basis, displacements=basis.displacements[:, :k_shape],
                                        neutral=basis.neutral[:k_shape])
        return dataclasses.replace(self, shape=self.shape.truncate(k_shape), texture=texture,
                                   au_basis=basis)

    def with_au_basis(self, basis: AUBasis) -> "MorphableModel":
        """A copy carrying ``basis`` (see :func:`learn_au_displacements`)."""
        return dataclasses.replace(self, au_basis=basis)

    def synthesise(self, facs, intensity: float | Mapping = 1.0, *,
                   base: str = "neutral") -> np.ndarray:
        """A mesh showing a FACS combination: base + Σ AU displacements.

        Parameters
        ----------
        facs : str, FacsCombo or iterable of codes
            For example ``"12+25"``.
        intensity : float or mapping
            Scale of all AUs, or ``{code: scale}``; see :meth:`AUBasis.weights`.
        base : {"neutral", "mean"}
            Start from the mean neutral parameters or from the model mean.

        Returns
        -------
        (n, 3) float32, mm

        Raises
        ------
        ParameterError
            Without an AU basis, or for an AU the basis does not know.
        FacsParseError
            For a malformed FACS string.
        """
        if self.au_basis is None:
            raise ParameterError(f"model {self.name!r} has no AU basis; attach one with "
                                 "with_au_basis(learn_au_displacements(...))")
        if base not in ("neutral", "mean"):
            raise ParameterError(f"base must be 'neutral' or 'mean', got {base!r}")
        b = self.au_basis.parameters(facs, intensity)
        if base == "mean":
            b = b - self.au_basis.neutral
        return self.reconstruct(b)


# -- building -------------------------------------------------------------------------

def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _fingerprint(params: Mapping, trained_on: pd.DataFrame, *results: PCAResult) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps(_jsonable(params), sort_keys=True).encode())
    digest.update(pd.util.hash_pandas_object(trained_on, index=False).to_numpy().tobytes())
    # The means and total variances are deterministic functions of every
    # training sample, so they stand in for hashing the data itself.
    for result in results:
        digest.update(np.ascontiguousarray(result.mean).tobytes())
        digest.update(np.float64(result.total_variance).tobytes())
    return digest.hexdigest()


def build_model(shape_blocks, texture_blocks, faces: np.ndarray, uv_grid: np.ndarray,
                trained_on=None, *, n_components: int | None = None,
                n_texture_components: int | None = None,
                variance_kept: float | None = 0.98, name: str = "model",
                method: str = "auto", block_size: int = 256, seed: int = 0,
                max_components: int = 256, texture_shape: tuple | None = None,
                provenance: Mapping | None = None) -> MorphableModel:
    """Build a morphable model by streaming PCA (the paper's Step 6).

    Parameters
    ----------
    shape_blocks : callable or (frames, n, 3) array-like
        Aligned meshes in mm: a numpy/Zarr array read ``block_size`` frames
        at a time, or a callable returning a fresh iterator of
        ``(b, n, 3)`` (or ``(b, 3n)``) blocks at each call.
    texture_blocks : callable, array-like or None
        Texture samples, blocked the same way; None for a shape-only model.
    faces : (f, 3) int array
    uv_grid : (n, 2) float array
    trained_on : DataFrame or iterable of (sequence_id, frame), optional
        One row per training frame, in block order.
    n_components, n_texture_components : int, optional
        Components to keep; otherwise chosen by ``variance_kept``.
    variance_kept : float, optional
        Share of variance to keep when the count is not given.
    name : str
    method, block_size, seed, max_components
        Passed to :func:`d3dfacs.geometry.pca.streaming_pca`.
    texture_shape : tuple, optional
        Shape of one texture sample (default ``(n, 3)``).
    provenance : mapping, optional
        Extra provenance (for example the input store's fingerprint).

    Returns
    -------
    MorphableModel
    """
    uv_grid = np.asarray(uv_grid, dtype=np.float64)
    trained = _trained_on_frame(trained_on)
    common = dict(method=method, block_size=block_size, seed=seed,
                  max_components=max_components, variance_kept=variance_kept)
    shape_pca = streaming_pca(shape_blocks, n_components=n_components, **common)
    if shape_pca.mean.shape[0] != 3 * uv_grid.shape[0]:
        raise ParameterError(f"shape blocks have {shape_pca.mean.shape[0]} values per frame "
                             f"but uv_grid has {uv_grid.shape[0]} vertices")
    if len(trained) and len(trained) != shape_pca.n_samples:
        raise ParameterError(f"trained_on has {len(trained)} rows but the shape blocks hold "
                             f"{shape_pca.n_samples} frames")
    texture = None
    texture_pca = None
    if texture_blocks is not None:
        texture_pca = streaming_pca(texture_blocks, n_components=n_texture_components, **common)
        if texture_pca.n_samples != shape_pca.n_samples:
            raise ParameterError(f"{texture_pca.n_samples} texture samples but "
                                 f"{shape_pca.n_samples} meshes")
        texture = LinearModel.from_pca(texture_pca)
    params = dict(common, n_components=n_components,
                  n_texture_components=n_texture_components,
                  pca_method=shape_pca.method, n_samples=shape_pca.n_samples)
    record = {"fingerprint": _fingerprint(params, trained, shape_pca,
                                            *([texture_pca] if texture_pca else [])), "params": params,
              "code_version": __version__}
    record.update(_jsonable(dict(provenance or {})))
    return MorphableModel(name=name, shape=LinearModel.from_pca(shape_pca), texture=texture,
                          faces=faces, uv_grid=uv_grid, trained_on=trained,
                          provenance=_jsonable(record), texture_shape=texture_shape)


# -- dynamic parameterisation (Section 5) ------------------------------------------------

def parameterise_sequence(model: MorphableModel, meshes: np.ndarray, *,
                          n_components: int | None = None) -> np.ndarray:
    """Shape parameters ``b_X(t)`` of every frame of a sequence (eq. 4).

    Parameters
    ----------
    model : MorphableModel
    meshes : (frames, n, 3) float array, mm, aligned
    n_components : int, optional
        Keep only the first parameters.

    Returns
    -------
    (frames, k) float32
    """
    meshes, single = model._mesh_batch(meshes)
    if single:
        meshes = meshes[None]
    b = model.project(meshes)
    if n_components is not None:
        b = b[:, :int(n_components)]
    return b.astype(np.float32)


def resynthesise(model: MorphableModel, b_t: np.ndarray) -> np.ndarray:
    """Meshes from a parameter trajectory (eq. 3): ``(frames, n, 3)`` float32 mm."""
    b_t = np.asarray(b_t)
    if b_t.ndim != 2:
        raise ParameterError(f"b_t must be (frames, k), got {b_t.shape}")
    return model.reconstruct(b_t)


def resynthesis_report(model: MorphableModel, meshes: np.ndarray,
                       n_components: Iterable[int] | None = None) -> pd.DataFrame:
    """Storage saved and error made by parameterising a sequence.

    Parameters
    ----------
    model : MorphableModel
    meshes : (frames, n, 3) float array, mm, aligned
    n_components : iterable of int, optional
        Model sizes to try; default 1, 2, 4, ... up to all components.

    Returns
    -------
    DataFrame
        One row per size: ``n_components``, ``variance_kept`` (training
        share), ``mean_error_mm``, ``rms_error_mm``, ``max_error_mm``
        (per-vertex Euclidean distances), ``param_bytes`` (float32
        ``b(t)``), ``mesh_bytes`` (float32 meshes) and ``storage_ratio``
        (``mesh_bytes / param_bytes``; the shared model itself is not
        counted).
    """
    meshes, single = model._mesh_batch(meshes)
    if single:
        meshes = meshes[None]
    k_all = model.shape.n_components
    if n_components is None:
        sizes = sorted({min(2 ** i, k_all) for i in range(int(np.log2(k_all)) + 2)})
    else:
        sizes = sorted({int(k) for k in n_components})
        if sizes[0] < 1 or sizes[-1] > k_all:
            raise ParameterError(f"n_components must lie in 1..{k_all}, got {sizes}")
    b = model.project(meshes)
    flat = meshes.reshape(meshes.shape[0], -1).astype(np.float64)
    mesh_bytes = meshes.shape[0] * model.n_vertices * 3 * 4
    rows = []
    for k in sizes:
        recon = model.shape.reconstruct(b[:, :k])
        error = np.linalg.norm((recon - flat).reshape(-1, 3), axis=1)
        param_bytes = meshes.shape[0] * k * 4
        rows.append({"n_components": k, "variance_kept": float(model.shape.cumulative_variance[k - 1]),
                     "mean_error_mm": float(error.mean()),
                     "rms_error_mm": float(np.sqrt(np.mean(error ** 2))),
                     "max_error_mm": float(error.max()), "param_bytes": param_bytes,
                     "mesh_bytes": mesh_bytes, "storage_ratio": mesh_bytes / param_bytes})
    return pd.DataFrame(rows)


# -- persistence -----------------------------------------------------------------------

def _open_group(group, mode: str):
    import zarr

    if isinstance(group, zarr.Group):
        return group
    try:
        return zarr.open_group(group, mode=mode)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
        raise StoreError(f"{group}: no Zarr group to read a model from ({exc})") from exc


#: Elements per chunk of a model array (4 MB of float32).
_CHUNK_ELEMENTS = 1 << 20


def _chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    # Component rows are read a few at a time (truncation, rendering modes):
    # at least 16 rows x d per chunk, a few MB for the full 90K-coordinate
    # model. Narrow tables (faces, uv_grid: d = 2 or 3) take as many rows as
    # fill a chunk; 16 rows there made thousands of tiny chunks (seconds to write).
    if len(shape) == 2:
        cols = max(1, min(shape[1], 1 << 18))
        rows = max(16, _CHUNK_ELEMENTS // cols)
        return (max(1, min(shape[0], rows)), cols)
    return tuple(max(1, min(s, _CHUNK_ELEMENTS)) for s in shape)


def _write(group, path: str, data: np.ndarray, dims: list[str], units: str = "1") -> None:
    from ..store.codecs import default_compressor  # the store's chain: ends with crc32c
    data = np.asarray(data)
    array = group.create_array(path, shape=data.shape, dtype=data.dtype,
                               chunks=_chunks(data.shape), dimension_names=dims,
                               compressors=default_compressor(data.dtype, dims),
                               attributes={"units": units})
    if data.size:
        array[...] = data


def _write_linear(group, path: str, model: LinearModel, coordinate: str,
                  units: str = "1") -> None:
    sub = group.create_group(path)
    sub.attrs["total_variance"] = float(model.total_variance)
    _write(group, f"{path}/mean", model.mean, [coordinate], units)
    _write(group, f"{path}/components", model.components, ["component", coordinate])
    _write(group, f"{path}/eigenvalues", model.eigenvalues, ["component"],
           "1" if units == "1" else f"{units}2")  # variances: units squared


def save_model(model: MorphableModel, group, *, overwrite: bool = False):
    """Write a model into ``group[model.name]`` (a Zarr v3 group).

    Parameters
    ----------
    model : MorphableModel
    group : zarr.Group, path or store
        The parent group; several models coexist under their names.
    overwrite : bool
        Replace a model of the same name (otherwise :class:`StoreError`).

    Returns
    -------
    zarr.Group
        The model's group. The layout is ``schemas/model.md``.
    """
    from ..names import check_name
    check_name(model.name, "model name")  # a Zarr key, a derived.step, the viewer's text
    parent = _open_group(group, "a")
    if model.name in parent:
        if not overwrite:
            raise StoreError(f"{parent.store_path}: model {model.name!r} exists "
                             "(pass overwrite=True to replace it)")
        del parent[model.name]
    g = parent.create_group(model.name)
    _write_linear(g, "shape", model.shape, "coordinate", "mm")
    if model.texture is not None:
        _write_linear(g, "texture", model.texture, "texture_value")
    _write(g, "faces", model.faces.astype(np.int32), ["face", "corner"])
    _write(g, "uv_grid", model.uv_grid, ["vertex", "uv"])
    codes, ids = pd.factorize(model.trained_on["sequence_id"], sort=True)
    _write(g, "trained_on_sequence", codes.astype(np.int32), ["sample"])
    _write(g, "trained_on_frame", model.trained_on["frame"].to_numpy(np.int32), ["sample"])
    if model.au_basis is not None:
        basis = model.au_basis
        sub = g.create_group("au_basis")
        sub.attrs.update({"ridge": basis.ridge, "residual_rms": basis.residual_rms})
        _write(g, "au_basis/codes", basis.codes.astype(np.int32), ["au"])
        _write(g, "au_basis/displacements", basis.displacements, ["au", "component"])
        _write(g, "au_basis/neutral", basis.neutral, ["component"])
        _write(g, "au_basis/counts", basis.counts.astype(np.int32), ["au"])
    # Attributes last: a group without them is an interrupted write.
    g.attrs.update({
        "kind": MODEL_KIND, "schema_version": SCHEMA_VERSION, "name": model.name,
        "n_vertices": model.n_vertices,
        "texture_shape": None if model.texture_shape is None else list(model.texture_shape),
        "trained_on_sequence_ids": [str(s) for s in ids],
        "provenance": _jsonable(model.provenance),
    })
    return g


def list_models(group) -> list[str]:
    """Names of the complete models stored in a group."""
    parent = _open_group(group, "r")
    return sorted(name for name, sub in parent.groups()
                  if sub.attrs.get("kind") == MODEL_KIND)


def _read(g, path: str) -> np.ndarray:
    from ..store.chunk_read import read_array
    try:
        array = g[path]
    except KeyError as exc:
        raise StoreError(f"{g.store_path}: model array {path!r} is missing") from exc
    return read_array(array)  # a damaged chunk: a StoreError naming its file


def _read_linear(g, path: str) -> LinearModel:
    try:
        model = LinearModel(_read(g, f"{path}/mean"), _read(g, f"{path}/components"),
                            _read(g, f"{path}/eigenvalues"),
                            g[path].attrs.get("total_variance"))
    except ParameterError as exc:
        raise SchemaError(f"{g.store_path}/{path}: {exc}") from exc
    return model


def load_model(group, name: str | None = None) -> MorphableModel:
    """Read a model written by :func:`save_model`.

    Parameters
    ----------
    group : zarr.Group, path or store
        The parent group, or the model's own group.
    name : str, optional
        Which model; may be omitted when ``group`` is a model or holds one.

    Raises
    ------
    StoreError
        No such model, an ambiguous choice, or a missing array.
    SchemaError
        Arrays that do not fit together.
    """
    parent = _open_group(group, "r")
    if name is None and parent.attrs.get("kind") == MODEL_KIND:
        g = parent
    else:
        if name is None:
            names = list_models(parent)
            if len(names) != 1:
                raise StoreError(f"{parent.store_path}: holds models {names}; pass name=")
            name = names[0]
        if name not in parent:
            raise StoreError(f"{parent.store_path}: no model {name!r} "
                             f"(models: {list_models(parent)})")
        g = parent[name]
    attrs = dict(g.attrs)
    if attrs.get("kind") != MODEL_KIND:
        raise StoreError(f"{g.store_path}: not a complete d3dfacs model (kind="
                         f"{attrs.get('kind')!r}; an interrupted save?)")
    if attrs.get("schema_version") != SCHEMA_VERSION:
        raise SchemaError(f"{g.store_path}: schema_version {attrs.get('schema_version')!r}, "
                          f"this code reads {SCHEMA_VERSION}")
    ids = np.asarray(attrs.get("trained_on_sequence_ids", []), dtype=object)
    codes = _read(g, "trained_on_sequence")
    frames = _read(g, "trained_on_frame")
    if codes.shape != frames.shape or (codes.size and (codes.min() < 0 or codes.max() >= len(ids))):
        raise SchemaError(f"{g.store_path}: trained_on arrays disagree with "
                          "trained_on_sequence_ids")
    trained = pd.DataFrame({"sequence_id": ids[codes].astype(str) if codes.size else
                            np.array([], dtype=str), "frame": frames.astype(np.int64)})
    basis = None
    if "au_basis" in g:
        sub = g["au_basis"]
        basis = AUBasis(codes=_read(g, "au_basis/codes"),
                        displacements=_read(g, "au_basis/displacements"),
                        neutral=_read(g, "au_basis/neutral"), counts=_read(g, "au_basis/counts"),
                        ridge=float(sub.attrs.get("ridge", 0.0)),
                        residual_rms=float(sub.attrs.get("residual_rms", float("nan"))))
    texture_shape = attrs.get("texture_shape")
    try:
        return MorphableModel(
            name=attrs.get("name", g.basename), shape=_read_linear(g, "shape"),
            texture=_read_linear(g, "texture") if "texture" in g else None,
            faces=_read(g, "faces"), uv_grid=_read(g, "uv_grid"), trained_on=trained,
            provenance=dict(attrs.get("provenance") or {}),
            texture_shape=None if texture_shape is None else tuple(texture_shape),
            au_basis=basis)
    except ParameterError as exc:
        raise SchemaError(f"{g.store_path}: {exc}") from exc


# -- export (the paper's Figure 5) ---------------------------------------------------------

def checkerboard(shape: tuple[int, int] = (512, 512), squares: int = 16) -> np.ndarray:
    """A black-and-white checkerboard ``(rows, cols, 3)`` uint8 RGB image."""
    rows, cols = int(shape[0]), int(shape[1])
    if rows < 1 or cols < 1 or squares < 1:
        raise ParameterError(f"checkerboard needs positive sizes, got {shape}, {squares}")
    r = (np.arange(rows) * squares // rows)[:, None]
    c = (np.arange(cols) * squares // cols)[None, :]
    board = np.where((r + c) % 2 == 0, 235, 20).astype(np.uint8)
    return np.repeat(board[:, :, None], 3, axis=2)


def textured_obj_paths(out_path: "str | os.PathLike") -> dict[str, str]:
    """The ``obj``, ``mtl`` and ``png`` paths :func:`export_textured_obj` writes."""
    out_path = os.fspath(out_path)
    stem, _ = os.path.splitext(out_path)
    return {"obj": out_path, "mtl": stem + ".mtl", "png": stem + ".png"}


def export_textured_obj(mesh: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                        out_path: str | os.PathLike, texture="checkerboard", *,
                        faces_uv: np.ndarray | None = None, squares: int = 16,
                        texture_shape: tuple[int, int] = (512, 512),
                        overwrite: bool = False) -> dict[str, str]:
    """Write a mesh as OBJ + MTL + PNG texture (the paper's Figure 5).

    Parameters
    ----------
    mesh : (n, 3) float array, mm
    faces : (f, 3) int array
    uv : (n_uv, 2) float array
        OBJ texture coordinates (t upward).
    out_path : path-like
        The ``.obj`` path; the ``.mtl`` and ``.png`` go beside it, same stem.
    texture : "checkerboard" or (rows, cols, 3) uint8 RGB array
        A checkerboard shows how the surface stretches as it deforms.
    faces_uv : (f, 3) int array, optional
        Texture-coordinate faces where they differ from ``faces`` (seams).
    squares, texture_shape
        Checkerboard squares per side and image size.
    overwrite : bool
        Replace existing files of these three names; without it they are an
        error. The three are written all-or-nothing
        (:func:`d3dfacs.runtime.outdir.staged_files`): a failure replaces none, and
        no other file beside them is touched.

    Returns
    -------
    dict
        Paths written: ``obj``, ``mtl``, ``png``.

    Raises
    ------
    OutFolderError
        The folder is missing, or a file exists and not ``overwrite``.
    """
    import cv2

    from ..io.obj import write_obj

    paths = textured_obj_paths(out_path)
    base = os.path.splitext(os.path.basename(paths["obj"]))[0]
    if isinstance(texture, str):
        if texture != "checkerboard":
            raise ParameterError(f"texture must be 'checkerboard' or an image, got {texture!r}")
        image = checkerboard(texture_shape, squares)
    else:
        image = np.asarray(texture)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ParameterError(f"texture image must be (rows, cols, 3), got {image.shape}")
        image = np.clip(image, 0, 255).astype(np.uint8)
    with staged_files(list(paths.values()), overwrite=overwrite) as (obj, mtl, png):
        if not cv2.imwrite(str(png), image[:, :, ::-1]):
            raise ParameterError(f"{paths['png']}: OpenCV could not write the texture")
        mtl.write_text(f"newmtl {base}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
                       f"map_Kd {base}.png\n")
        # write_obj has no usemtl option yet; OBJ readers (trimesh among them)
        # only bind a material to faces after a usemtl line, so it rides on the
        # mtllib statement's line.
        write_obj(obj, mesh, uv, faces, faces_uv, header="d3dfacs morphable model export",
                  mtllib=f"{base}.mtl\nusemtl {base}")
    return paths


# -- the UV texture model of eq. 3 ------------------------------------------------------

def texture_size(shape: tuple[int, int], rows: int) -> tuple[int, int]:
    """``(rows, cols)`` of the texture model's UV image for a ``shape`` UV map.

    ``rows`` (at most the map's) with the map's aspect ratio kept.
    """
    rows = max(1, min(int(rows), int(shape[0])))
    return rows, max(1, int(round(shape[1] * rows / shape[0])))


def uv_texture_samples(textures: np.ndarray, masks: np.ndarray, region: np.ndarray,
                       rows: int) -> np.ndarray:
    """Registered UV textures as texture-model samples (eq. 3's ``I``).

    Each frame is reduced to ``texture_size(shape, rows)`` by the
    coverage-weighted area average of its covered pixels; inside ``region``
    (the model's face) a pixel no covered pixel reaches takes the value of
    the nearest one that is (a hole or the scan's edge, as Step 4's fill
    rule); outside ``region`` every sample is 0, so those pixels carry no
    variance and do not shape the components.

    Parameters
    ----------
    textures : (frames, rows_m, cols_m, 3) uint8, registered into one UV frame
    masks : (frames, rows_m, cols_m) bool, their coverage
    region : (rows_t, cols_t) bool, at the model's size
    rows : int

    Returns
    -------
    (frames, rows_t, cols_t, 3) float32, grey levels 0-255
    """
    import cv2
    from scipy import ndimage

    size = texture_size(textures.shape[1:3], rows)
    if tuple(region.shape) != size:
        raise ParameterError(f"texture region {region.shape} does not match the size {size}")
    out = np.zeros((len(textures),) + size + (3,), np.float32)
    for i, (texture, mask) in enumerate(zip(textures, masks)):
        coverage = np.asarray(mask, bool).view(np.uint8)
        weight = cv2.resize(coverage.astype(np.float32), size[::-1], interpolation=cv2.INTER_AREA)
        # Zeroing by a masked copy (uint8) = multiplying by the 0/1 coverage, in one pass.
        texture = np.ascontiguousarray(texture)
        zeroed = cv2.bitwise_and(texture, texture, mask=coverage).reshape(texture.shape)
        summed = cv2.resize(zeroed.astype(np.float32), size[::-1], interpolation=cv2.INTER_AREA)
        covered = weight > 1e-3
        if not covered.any():
            raise ParameterError(f"texture sample {i} has no covered pixel")
        image = np.where(covered[..., None], summed / np.maximum(weight, 1e-3)[..., None], 0)
        nearest = ndimage.distance_transform_edt(~covered, return_distances=False,
                                                 return_indices=True)
        image = image[nearest[0], nearest[1]]
        out[i] = np.where(region[..., None], image, 0.0)
    return out


def texture_region(masks: np.ndarray, rows: int, share: float = 0.5) -> np.ndarray:
    """Pixels (at the model's size) covered in at least ``share`` of ``masks``."""
    import cv2

    size = texture_size(masks.shape[1:3], rows)
    mean = np.mean([cv2.resize(m.astype(np.float32), size[::-1], interpolation=cv2.INTER_AREA)
                    for m in masks], axis=0)
    return mean >= share


def model_texture_image(model: MorphableModel, b_I: np.ndarray | None = None) -> np.ndarray | None:
    """The model's UV texture ``I_mean + P_I b_I`` as a uint8 image, or None.

    None when the model has no texture model or its texture is per-vertex
    colours rather than a UV image.
    """
    if model.texture is None or len(model.texture_shape) != 3:
        return None
    if b_I is None:
        image = model.texture.mean.reshape(model.texture_shape)
    else:
        image = model.reconstruct_texture(np.asarray(b_I, np.float64))
    if not np.isfinite(image).all():  # clip keeps NaN, and its uint8 cast is undefined
        raise ParameterError("model_texture_image: b_I or the model's texture is not finite")
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
