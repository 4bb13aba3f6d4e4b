"""Optimal-step non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007).

The dense registration that LSFM and menpo3d use: a source mesh (a template,
or one scan) is deformed onto a target surface by one affine transform per
source vertex, ``x_i -> [x_i, 1] X_i`` with ``X_i`` a ``4 x 3`` matrix. For a
fixed stiffness ``alpha`` the cost

    E(X) = alpha^2 sum_{edges (i, j)} ||G (X_i - X_j)||_F^2      (stiffness)
         + sum_i w_i^2 ||[x_i, 1] X_i - u_i||^2                   (data)
         + beta^2 sum_l ||sum_k b_lk [x_k, 1] X_k - y_l||^2       (landmarks)

(``G = diag(1, 1, 1, gamma)`` trades the linear part against the
translation) is quadratic in ``X``, so each step is one sparse linear
least-squares solve; the correspondences ``u_i`` are then recomputed and
the solve repeated until ``X`` stops moving, for each ``alpha`` of a
decreasing schedule: a stiff, nearly global affine fit first, local
detail last. That is the "optimal step": for fixed matches each step is the
exact minimiser, not a gradient step.

Missing data: the weight ``w_i`` is 0 (no match) when the nearest target
vertex lies on the target's boundary (the rim of a hole or of the scan, so
the match would be a snap to the rim), is farther than ``reject_mm``, or
has a normal more than ``normal_angle_deg`` from the deformed source
normal. Such source vertices are carried by their neighbours through the
stiffness term. Holes of the source need nothing special: the stiffness
term runs over the source's own edges. The match ``u_i`` is the projection
of the deformed vertex onto the tangent plane of its nearest target vertex,
which approximates the closest surface point to second order in the
spacing without a triangle search.

Frames and units: with landmarks, the target is first mapped into the
source's frame by the landmark similarity (scale included: the target may
be in micrometres, or another scanner's frame), the fit runs there in mm,
and the result is mapped back into the target's frame. Internally the
coordinates are centred on the source and divided by its RMS radius, so
that the schedule does not depend on the source's units or position.
Positions are ``(n, 3)`` float arrays, rotations act as ``x @ R.T + t``
(see :mod:`.rigid`).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from ..errors import ParameterError
from .rigid import (_angle, _positive, check_mesh, check_points, icp_point_to_plane, kabsch,
                    surface_facts)

__all__ = ["NicpResult", "nicp", "DEFAULT_STIFFNESS", "DEFAULT_LANDMARK_WEIGHTS"]

#: Stiffness schedule ``alpha`` (dimensionless, per edge relative to the
#: per-vertex data weight 1, coordinates at unit RMS radius), stiff to soft.
#: Softer than menpo3d's ``(50, 20, 5, 2, 0.8, 0.5, 0.35, 0.2)``: here the
#: landmark similarity (or ``rigid_init``) has already removed the global
#: pose, and a stiff, nearly affine first stage drags the whole surface
#: along itself to absorb local bumps, which the later stages cannot undo
#: (their matches pull along the normals only). On the planted-bump mesh of
#: ``tests/test_nicp.py`` the mean vertex error was 1.5 mm starting at
#: ``alpha = 10`` against 0.3 mm starting at 1.
DEFAULT_STIFFNESS = (1.0, 0.5, 0.2, 0.1)
#: Landmark weights ``beta`` per stage: they pull the early stages and fade
#: out so that the surface, not a few noisy points, decides the detail.
DEFAULT_LANDMARK_WEIGHTS = (5.0, 2.0, 0.5, 0.0)

# Weight of a pull of each X_i towards its previous value: keeps the normal
# equations positive definite for source vertices in no face and parts with
# no match at all, while far too small to bias a constrained solution.
_DAMPING = 1e-6
# Relative residual and most steps of the iterative refinement of the
# solves within a stage (see _solve).
_REFINE_RTOL, _REFINE_STEPS = 1e-6, 8


class NicpResult(NamedTuple):
    """The outcome of :func:`nicp`.

    Attributes
    ----------
    vertices : (n, 3) float64
        The deformed source vertices, in the target's frame and units.
    valid : (n,) bool
        Vertices matched to the target surface in the last iteration (not
        over a hole of the target, not in a hole of the source, within the
        distance and normal limits). The others are interpolated by the
        stiffness term only.
    n_iterations : int
        Linear solves over all stages.
    similarity : (R (3, 3), t (3,), s float)
        The landmark similarity from the target's frame into the source's,
        ``source ~ s * target @ R.T + t`` (identity without landmarks).
    residual_mm : float
        RMS distance from the valid deformed vertices to their matches, in
        source units (mm).
    """

    vertices: np.ndarray
    valid: np.ndarray
    n_iterations: int
    similarity: tuple
    residual_mm: float


def _schedule(values, name: str, n: int | None = None) -> np.ndarray:
    values = np.atleast_1d(np.asarray(values, dtype=np.float64))
    if values.ndim != 1 or len(values) == 0 or not np.isfinite(values).all() or (values < 0).any():
        raise ParameterError(f"{name} must be a non-empty list of finite numbers >= 0")
    if n is not None and len(values) != n:
        raise ParameterError(f"{name} has {len(values)} stages but stiffness has {n}")
    return values


def _check_landmarks(source_landmarks, target_landmarks):
    if (source_landmarks is None) != (target_landmarks is None):
        raise ParameterError("give both source_landmarks and target_landmarks, or neither")
    if source_landmarks is None:
        return None, None
    src = check_points(source_landmarks, "source_landmarks")
    tgt = check_points(target_landmarks, "target_landmarks")
    if len(src) != len(tgt):
        raise ParameterError(f"source_landmarks has {len(src)} points but target_landmarks has "
                             f"{len(tgt)}")
    if len(src) < 3:
        raise ParameterError(f"need at least 3 landmarks for the similarity, got {len(src)}")
    return src, tgt


def _bind_landmarks(vertices, faces, landmarks, limit: float) -> sp.csr_matrix:
    """Barycentric binding ``(L, n)`` of landmark positions to the source surface.

    Each landmark goes to the closest point on the faces around its nearest
    vertex (the closest point of a smooth mesh lies on one of them). A
    landmark farther than ``limit`` from the surface (in a hole of the
    source, or in another frame) would bind to the wrong place: refused.
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    referenced = np.unique(faces)
    _, near = cKDTree(vertices[referenced]).query(landmarks)
    near = referenced[near]
    ring = mesh.vertex_faces[near]                       # (L, k), padded with -1
    lm = np.repeat(np.arange(len(landmarks)), ring.shape[1])
    cand = ring.ravel()
    lm, cand = lm[cand >= 0], cand[cand >= 0]
    tri = vertices[faces[cand]]
    closest = trimesh.triangles.closest_point(tri, landmarks[lm])
    dist = np.linalg.norm(closest - landmarks[lm], axis=1)
    order = np.lexsort((dist, lm))                       # by landmark, then distance
    best = order[np.unique(lm[order], return_index=True)[1]]
    far = np.flatnonzero(dist[best] > limit)
    if far.size:
        raise ParameterError(f"source_landmarks[{far[0]}] is farther than reject_mm from the "
                             f"source surface (in a hole, or not in the source's frame)")
    bary = trimesh.triangles.points_to_barycentric(tri[best], closest[best])
    rows = np.repeat(np.arange(len(landmarks)), 3)
    return sp.csr_matrix((bary.ravel(), (rows, faces[cand[best]].ravel())),
                         shape=(len(landmarks), len(vertices)))


def _homogeneous_rows(vertices: np.ndarray, binding: sp.csr_matrix | None = None) -> sp.csr_matrix:
    """``D`` with ``(D X)_i = [x_i, 1] X_i``; with a binding ``B``, ``(B D) X``."""
    n = len(vertices)
    hom = np.hstack([vertices, np.ones((n, 1))])
    cols = 4 * np.arange(n)[:, None] + np.arange(4)
    D = sp.csr_matrix((hom.ravel(), (np.repeat(np.arange(n), 4), cols.ravel())), shape=(n, 4 * n))
    return D if binding is None else (binding @ D).tocsr()


def _stiffness(faces: np.ndarray, n: int, gamma: float) -> sp.csr_matrix:
    """``(M kron G)^T (M kron G)`` for the node-arc incidence ``M`` of the edges."""
    edges = trimesh.Trimesh(np.zeros((n, 3)), faces, process=False,
                            validate=False).edges_unique
    e = len(edges)
    M = sp.csr_matrix((np.r_[np.ones(e), -np.ones(e)],
                       (np.r_[np.arange(e), np.arange(e)], np.r_[edges[:, 0], edges[:, 1]])),
                      shape=(e, n))
    G = sp.diags([1.0, 1.0, 1.0, gamma])
    MG = sp.kron(M, G, format="csr")
    return (MG.T @ MG).tocsc()


class _Target:
    """The target surface's k-d tree, normals and rim, for matching."""

    def __init__(self, vertices, faces):
        normals, boundary, referenced = surface_facts(vertices, faces)
        self.ids = np.flatnonzero(referenced)
        self.tree = cKDTree(vertices[self.ids])
        self.vertices, self.normals, self.boundary = vertices, normals, boundary

    def match(self, points, point_normals, reject, cos_limit):
        """Tangent-plane matches ``(u (n, 3), normals (n, 3), w (n,) in {0, 1})``."""
        dist, idx = self.tree.query(points, distance_upper_bound=reject)
        keep = np.isfinite(dist)
        j = self.ids[np.where(keep, idx, 0)]
        nj = self.normals[j]
        keep &= ~self.boundary[j]
        keep &= np.einsum("ij,ij->i", point_normals, nj) >= cos_limit
        offset = np.einsum("ij,ij->i", points - self.vertices[j], nj)
        u = points - offset[:, None] * nj
        return u, nj, keep.astype(np.float64)


def nicp(source_vertices, source_faces, target_vertices, target_faces,
         source_landmarks=None, target_landmarks=None, *,
         stiffness: Sequence[float] = DEFAULT_STIFFNESS,
         landmark_weights: Sequence[float] | None = None,
         gamma: float = 1.0, reject_mm: float = 10.0, normal_angle_deg: float = 60.0,
         eps: float = 1e-4, max_inner: int = 20,
         rigid_init: bool = False) -> NicpResult:
    """Deform the source mesh onto the target surface (optimal-step NICP).

    Parameters
    ----------
    source_vertices : (n, 3) float, mm
    source_faces : (m, 3) int
        The source's triangles; its holes and unreferenced vertices are
        allowed (the latter are never valid).
    target_vertices : (k, 3) float, any unit
        In mm and the source's frame without landmarks; in any frame and
        unit with them.
    target_faces : (l, 3) int
    source_landmarks, target_landmarks : (L, 3) float, optional
        Corresponding landmark positions (``L >= 3``, not collinear), on or
        near each surface, both or neither. They fix the similarity between
        the two frames and pull the early stages.
    stiffness : sequence of float >= 0
        The ``alpha`` schedule, one stage each (see the module docstring).
    landmark_weights : sequence of float >= 0, optional
        ``beta`` per stage; by default :data:`DEFAULT_LANDMARK_WEIGHTS`
        (padded with zeros or cut to the schedule's length).
    gamma : float, > 0
        Weight of the translation part in the stiffness term.
    reject_mm : float, > 0
        Largest match distance, mm (source units).
    normal_angle_deg : float in (0, 180]
        Largest angle between the deformed source normal and the matched
        target normal.
    eps : float, > 0
        A stage ends when the RMS change of the ``X_i`` is below ``eps``
        (dimensionless at unit radius: about ``eps x radius`` mm).
    max_inner : int, >= 1
        Most solves per stage.
    rigid_init : bool
        Start from a robust point-to-plane ICP fit
        (:func:`.rigid.icp_point_to_plane`) after the landmark similarity.
        The matches pull along the target's normals only, so a rigid offset
        *along* the surface takes NICP hundreds of solves to undo, where ICP
        removes it in a few cheap steps; but a rigid fit of a deformed
        target is itself biased by the deformation (1-2 mm on the test
        meshes), so it is off by default and meant for scans without
        landmarks that are not yet in one frame.

    Returns
    -------
    NicpResult
        ``(vertices (n, 3) in the target's frame, valid (n,) bool, ...)``.

    Raises
    ------
    ParameterError
        Malformed meshes (shape, NaN, face index out of range), mismatched
        landmarks or bad parameters, before any work.

    Notes
    -----
    Cost: one sparse LU factorisation (SuperLU, symmetric mode) of the
    ``4n x 4n`` normal equations per stage, whose fill grows roughly like
    ``n log n`` for a surface mesh (about 3 s and 20M entries at 18K
    vertices); each further solve of the stage is a few steps of
    iterative refinement with that factor, plus a k-d tree query and the
    deformed normals. ``benchmarks/bench_nicp.py`` measures the total:
    21 CPU seconds for a 17.7K-vertex face with the default schedule (21
    solves), against 0.6 s for rigid ICP.
    Memory is dominated by the factor (a few hundred MB at 20K vertices).

    Accuracy: the matches fix the normal component of the displacement;
    the component along the surface is decided by the stiffness term, so
    vertex correspondence is only as good as the deformation is smooth
    and the surface has features (``tests/test_nicp.py`` states the bounds).
    """
    src, src_faces = check_mesh(source_vertices, source_faces, "source")
    tgt, tgt_faces = check_mesh(target_vertices, target_faces, "target")
    src_lm, tgt_lm = _check_landmarks(source_landmarks, target_landmarks)
    alphas = _schedule(stiffness, "stiffness")
    if landmark_weights is None:
        betas = np.zeros(len(alphas))
        k = min(len(alphas), len(DEFAULT_LANDMARK_WEIGHTS))
        betas[:k] = DEFAULT_LANDMARK_WEIGHTS[:k]
    else:
        betas = _schedule(landmark_weights, "landmark_weights", len(alphas))
    gamma = _positive(gamma, "gamma")
    reject_mm = _positive(reject_mm, "reject_mm")
    cos_limit = np.cos(np.radians(_angle(normal_angle_deg, "normal_angle_deg")))
    eps = _positive(eps, "eps")
    if int(max_inner) < 1:
        raise ParameterError(f"max_inner must be >= 1, got {max_inner}")

    # Target into the source's frame (the landmark similarity), then both
    # into unit-radius coordinates centred on the source.
    if src_lm is None:
        R, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        R, t, s = kabsch(tgt_lm, src_lm, scale=True)
        if not s > 0:
            raise ParameterError("target_landmarks are all at one point: no similarity")
    referenced = np.zeros(len(src), dtype=bool)
    referenced[src_faces.ravel()] = True
    centre = src[referenced].mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((src[referenced] - centre) ** 2, axis=1))))
    if not radius > 0:
        raise ParameterError("source vertices are all at one point")

    def to_unit(points_in_target_frame):
        return (s * points_in_target_frame @ R.T + t - centre) / radius

    x = (src - centre) / radius
    target = _Target(to_unit(tgt), tgt_faces)
    start = np.vstack([np.eye(3), np.zeros((1, 3))])
    if rigid_init:
        fit = icp_point_to_plane(x, src_faces, target.vertices, tgt_faces,
                                 reject_mm=reject_mm / radius, normal_angle_deg=normal_angle_deg,
                                 tol_mm=1e-7)
        start = np.vstack([fit.R.T, fit.t])
    X, n_solves = _fit(x, src_faces, referenced, target, start, alphas, betas, gamma,
                       reject_mm / radius, cos_limit, eps, int(max_inner),
                       None if src_lm is None else (src_lm - centre) / radius,
                       None if tgt_lm is None else to_unit(tgt_lm))
    X = _adopt_nearest(x, X, referenced)
    moved = _homogeneous_rows(x) @ X
    # The valid mask and residual are those of the final positions' matches.
    u, _, w = target.match(moved, surface_facts(moved, src_faces)[0], reject_mm / radius, cos_limit)
    deformed = moved * radius + centre                   # source frame, mm
    valid = (w > 0) & referenced
    res = np.linalg.norm(deformed - (u * radius + centre), axis=1)[valid]
    residual = float(np.sqrt(np.mean(res ** 2))) if res.size else float("nan")
    out = ((deformed - t) @ R) / s                       # back into the target's frame
    return NicpResult(vertices=out, valid=valid, n_iterations=n_solves,
                      similarity=(R, t, float(s)), residual_mm=residual)


def _adopt_nearest(x, X, referenced):
    """Give each vertex in no face the transform of its nearest vertex in one
    (it has no edges, so the stiffness term cannot carry it)."""
    lonely = np.flatnonzero(~referenced)
    if lonely.size == 0:
        return X
    ids = np.flatnonzero(referenced)
    _, near = cKDTree(x[ids]).query(x[lonely])
    X = X.reshape(-1, 4, 3).copy()
    X[lonely] = X[ids[near]]
    return X.reshape(-1, 3)


def _factorise(lhs: sp.csc_matrix):
    # The matrices are symmetric positive definite: a symmetric ordering and
    # no pivoting search (SuperLU's symmetric mode).
    return splu(lhs.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


def _solve(lhs: sp.csc_matrix, rhs: np.ndarray, x0: np.ndarray, factor):
    """Solve ``lhs X = rhs`` for the 3 columns; returns ``(X, factor)``.

    Within a stage only the match weights change between solves, so the
    stage's factorisation of an earlier ``lhs`` is reused by iterative
    refinement from the previous ``X`` (each step one 3-column triangular
    solve, where a new factorisation costs seconds at 20K vertices); a
    fresh factor is made when refinement stalls, so every solve reaches
    the same relative residual.
    """
    if factor is not None:
        X = x0
        scale = np.linalg.norm(rhs)
        residual = rhs - lhs @ X
        for _ in range(_REFINE_STEPS):
            size = np.linalg.norm(residual)
            if size <= _REFINE_RTOL * scale:
                return X, factor
            X = X + factor.solve(residual)
            residual = rhs - lhs @ X
            if np.linalg.norm(residual) > 0.7 * size:    # stalled: the weights moved a lot
                break
        if np.linalg.norm(residual) <= _REFINE_RTOL * scale:
            return X, factor
    factor = _factorise(lhs)
    return factor.solve(rhs), factor


def _fit(x, faces, referenced, target, start, alphas, betas, gamma, reject, cos_limit, eps,
         max_inner, src_lm, tgt_lm_unit):
    """The stage loop over unit-radius coordinates; returns ``(X, solves)``."""
    n = len(x)
    D = _homogeneous_rows(x)
    S = _stiffness(faces, n, gamma)
    DL = None
    if src_lm is not None:
        DL = _homogeneous_rows(x, _bind_landmarks(x, faces, src_lm, reject))
        DLtDL, DLtY = (DL.T @ DL).tocsc(), DL.T @ tgt_lm_unit
    X = np.tile(start, (n, 1))                           # one start transform for all
    damping = sp.identity(4 * n, format="csc") * _DAMPING
    n_solves = 0
    for alpha, beta in zip(alphas, betas):
        block = alpha ** 2 * S + damping
        if DL is not None and beta > 0:
            block = block + beta ** 2 * DLtDL
        factor = None
        for _ in range(max_inner):
            points = D @ X
            u, _, w = target.match(points, surface_facts(points, faces)[0], reject, cos_limit)
            w[~referenced] = 0.0
            lhs = block + D.T @ sp.diags(w ** 2) @ D
            rhs = D.T @ (w[:, None] ** 2 * u) + _DAMPING * X
            if DL is not None and beta > 0:
                rhs = rhs + beta ** 2 * DLtY
            X_new, factor = _solve(lhs.tocsc(), rhs, X, factor)
            n_solves += 1
            change = float(np.sqrt(np.mean((X_new - X) ** 2)))
            X = X_new
            if change < eps:
                break
    return X, n_solves
