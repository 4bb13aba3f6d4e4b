"""Smooth fill of unknown vertex values over a triangle mesh's graph.

A registered mesh has vertices a frame's scan does not cover (scan holes,
the scan's edge). Their 3D positions and colours are filled from the
covered vertices by solving a sparse linear system over the mesh's edge
graph, with the covered vertices as Dirichlet boundary:

- ``order=1`` (membrane, Laplace): ``(L x)_u = 0`` at every unknown vertex
  ``u``; ``L = D - A`` is the uniform graph Laplacian. Each unknown is the
  mean of its neighbours, so values stay within the known values' range
  (the discrete maximum principle) and, on a regular grid, any function
  linear in the grid coordinates (a plane) is reproduced exactly.
- ``order=2`` (biharmonic, thin plate): ``x`` minimises ``||L x||^2`` over
  all vertices with the known values fixed, i.e. ``(L^T L x)_u = 0``. On a
  regular grid, functions quadratic in the grid coordinates are reproduced
  exactly when the unknowns lie two rings or more inside the mesh's
  boundary (``L`` of a quadratic is then constant on every row the
  unknowns touch, and ``L`` is symmetric with zero row sums), so a curved
  surface is continued with its curvature rather than flattened.

Uniform (graph) weights, not cotangent weights: the meshes are sampled on a
regular grid of the template's UV space, which is the parametrisation the
fill should be smooth in; geometric weights would need the very positions
being filled.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from ..errors import ParameterError


def mesh_adjacency(faces: np.ndarray, n_vertices: int) -> sparse.csr_matrix:
    """Symmetric 0/1 vertex adjacency of a triangle mesh's edges.

    Parameters
    ----------
    faces : (f, 3) int
    n_vertices : int

    Returns
    -------
    (n_vertices, n_vertices) csr_matrix of float64
    """
    faces = np.asarray(faces, np.int64)
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adjacency = sparse.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices,) * 2).tocsr()
    adjacency.data[:] = 1.0  # an edge shared by two faces is still one edge
    return adjacency


class MeshFill:
    """Membrane or biharmonic fill on one mesh topology (reused frame by frame).

    Parameters
    ----------
    faces : (f, 3) int
    n_vertices : int
    """

    def __init__(self, faces: np.ndarray, n_vertices: int):
        adjacency = mesh_adjacency(faces, n_vertices)
        degree = np.asarray(adjacency.sum(axis=1)).ravel()
        self.laplacian = (sparse.diags(degree) - adjacency).tocsr()
        self.bilaplacian = (self.laplacian.T @ self.laplacian).tocsr()
        self.n_components, self.component = csgraph.connected_components(adjacency,
                                                                          directed=False)

    def fill(self, values: np.ndarray, known: np.ndarray, order: int = 1) -> np.ndarray:
        """Values at the unknown vertices from the known ones.

        Parameters
        ----------
        values : (n, c) float
            Known rows are kept; the others are ignored.
        known : (n,) bool
        order : {1, 2}
            1: membrane (Laplace); 2: biharmonic.

        Returns
        -------
        (n, c) float64
            ``values`` where known, the fill elsewhere.

        Raises
        ------
        ParameterError
            If a connected piece of the mesh has no known vertex (its fill
            is undetermined), or for an unknown ``order``.
        """
        if order not in (1, 2):
            raise ParameterError(f"fill order must be 1 (membrane) or 2 (biharmonic), not {order}")
        known = np.asarray(known, bool)
        out = np.array(values, dtype=np.float64, copy=True)
        squeeze = out.ndim == 1
        out = out[:, None] if squeeze else out
        unknown = np.flatnonzero(~known)
        if len(unknown) == 0:
            return out[:, 0] if squeeze else out
        anchored = np.bincount(self.component[known], minlength=self.n_components) > 0
        if not anchored.all():
            raise ParameterError(f"{int((~anchored).sum())} connected piece(s) of the mesh "
                                 "have no known vertex to fill from")
        system = self.laplacian if order == 1 else self.bilaplacian
        fixed = np.flatnonzero(known)
        rows = system[unknown]
        rhs = -(rows[:, fixed] @ out[fixed])
        out[unknown] = splu(rows[:, unknown].tocsc()).solve(np.asarray(rhs))
        return out[:, 0] if squeeze else out
