"""The dynamic 3D morphable model: shape and texture PCA models over one mesh
topology (eq. 3), with the training frames, provenance and an optional AU
basis for synthesis.

After registration and Procrustes alignment (Section 4.3) every frame is a
mesh with the same vertices and faces, and every UV texture is in one
common frame. Two PCA models then describe them::

    X' = X_mean + P_X b_X        I' = I_mean + P_I b_I          (eq. 3)
    b_X = P_Xᵀ (X' - X_mean)     b_I = P_Iᵀ (I' - I_mean)       (eq. 4)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import pandas as pd

from ..errors import ParameterError
from .au_basis import AUBasis
from .linear import LinearModel

__all__ = ["MorphableModel", "trained_on_frame"]


def trained_on_frame(trained_on) -> pd.DataFrame:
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
    trained_on: pd.DataFrame = field(default_factory=lambda: trained_on_frame(None))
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
        if self.au_basis is not None and self.au_basis.has_texture and (
                self.texture is None or self.au_basis.texture_displacements.shape[1]
                != self.texture.n_components):
            raise ParameterError("AU basis has texture displacements for "
                                 f"k_I={self.au_basis.texture_displacements.shape[1]} but the "
                                 "model's texture has "
                                 f"{0 if self.texture is None else self.texture.n_components}")
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "uv_grid", uv)
        object.__setattr__(self, "trained_on", trained_on_frame(self.trained_on))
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
            kept = {}
            if basis.has_texture:
                k_i = texture.n_components
                kept = {"texture_displacements": basis.texture_displacements[:, :k_i],
                        "texture_neutral": basis.texture_neutral[:k_i]}
            basis = dataclasses.replace(basis, displacements=basis.displacements[:, :k_shape],
                                        neutral=basis.neutral[:k_shape], **kept)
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
        _check_base(base)
        return self.reconstruct(_from_base(self.au_basis.parameters(facs, intensity),
                                           self.au_basis.neutral, base))

    def synthesise_texture(self, facs, intensity: float | Mapping = 1.0, *,
                           base: str = "neutral") -> np.ndarray:
        """The texture showing a FACS combination: base + Σ AU texture displacements.

        The texture counterpart of :meth:`synthesise` (same arguments): the
        AUs' wrinkles, lip colour and mouth interior, as learnt from the
        peak frames' texture parameters.

        Returns
        -------
        ``texture_shape`` float32, grey levels (0-255, not clipped)

        Raises
        ------
        ParameterError
            Without a texture model, or an AU basis with texture displacements.
        """
        self._need_texture()
        if self.au_basis is None or not self.au_basis.has_texture:
            raise ParameterError(f"model {self.name!r} has no AU texture displacements "
                                 "(built before they were learnt, or without a texture "
                                 "model); rebuild it with build_model")
        _check_base(base)
        return self.reconstruct_texture(_from_base(
            self.au_basis.texture_parameters(facs, intensity), self.au_basis.texture_neutral, base))


def _check_base(base: str) -> None:
    if base not in ("neutral", "mean"):
        raise ParameterError(f"base must be 'neutral' or 'mean', got {base!r}")


def _from_base(b: np.ndarray, neutral: np.ndarray, base: str) -> np.ndarray:
    """AU-synthesised parameters ``b`` (neutral + displacements) from ``base``:
    as they are for ``"neutral"``, without the neutral for ``"mean"`` (the
    model mean is b = 0)."""
    return b - neutral if base == "mean" else b
