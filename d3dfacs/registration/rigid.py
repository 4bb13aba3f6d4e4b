"""Rigid and similarity alignment of two 3D surfaces that are not in correspondence.

Two raw scans of one face (or a template and a scan) come in arbitrary
head poses; before a non-rigid fit (:mod:`.nicp`) they are brought together
rigidly: first by the landmarks, when there are any (a closed-form
Kabsch/Umeyama fit, :func:`kabsch`), then refined by robust point-to-plane
ICP (:func:`icp_point_to_plane`), which needs no landmarks but only converges
from a start within some 10-20 degrees.

Conventions: positions are ``(n, 3)`` float arrays in mm; a rotation is a
proper ``(3, 3)`` matrix applied to row vectors as ``x @ R.T + t`` (with a
scale ``s``: ``s * x @ R.T + t``), which moves the *source* onto the
*target*. Meshes are ``(vertices (n, 3), faces (m, 3) int)`` triangle lists;
faces may leave holes and vertices may be unreferenced.

The one similarity fit of the package is
:func:`d3dfacs.geometry.procrustes.align_batch`; :func:`kabsch` only checks
its input and hands on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import ParameterError
from ..geometry.procrustes import align_rigid

__all__ = ["RigidResult", "icp_point_to_plane", "kabsch", "rigid_align"]

ROBUST_KERNELS = ("huber", "tukey", "none")


# -- input checks ------------------------------------------------------------------


def check_points(points, name: str) -> np.ndarray:
    """``points`` as a finite ``(n, 3)`` float64 array, else ParameterError."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ParameterError(f"{name}: expected (n, 3) positions, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ParameterError(f"{name}: positions must be finite (found NaN or inf)")
    return points


def check_mesh(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A ``(vertices, faces)`` pair checked for shape, finiteness and index range."""
    vertices = check_points(vertices, f"{name} vertices")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ParameterError(f"{name} faces: expected (m, 3) triangles with m >= 1, got shape "
                             f"{faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ParameterError(f"{name} faces: expected integer indices, got {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ParameterError(f"{name} faces: indices must be in [0, {len(vertices)}), got "
                             f"[{faces.min()}, {faces.max()}]")
    return vertices, faces.astype(np.int64)


def _positive(value, name: str) -> float:
    value = float(value)
    if not value > 0 or not np.isfinite(value):
        raise ParameterError(f"{name} must be a finite number > 0, got {value}")
    return value


def _angle(value, name: str) -> float:
    value = float(value)
    if not 0 < value <= 180:
        raise ParameterError(f"{name} must be in (0, 180] degrees, got {value}")
    return value


# -- mesh facts the two registrations share ------------------------------------------


def surface_facts(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                      np.ndarray]:
    """Unit vertex normals, the boundary (hole-edge) vertex mask and the
    referenced-vertex mask of a triangle mesh.

    A boundary vertex lies on an edge used by only one face: the rim of a
    hole or of the scan. Its nearest-point match is unreliable (a point over
    the hole snaps to the rim), so both registrations reject matches there,
    as Amberg et al. (2007) do for missing data.

    Returns
    -------
    normals : (n, 3) float64
        Area-weighted vertex normals (zero for an unreferenced vertex).
    boundary : (n,) bool
    referenced : (n,) bool
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    normals = np.array(mesh.vertex_normals, dtype=np.float64)
    rim = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    boundary = np.zeros(len(vertices), dtype=bool)
    boundary[mesh.edges_sorted[rim].ravel()] = True
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces.ravel()] = True
    normals[~referenced] = 0.0
    return normals, boundary, referenced


def robust_weights(residual: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    """IRLS weights of a Huber or Tukey M-estimator for residuals (mm).

    ``scale`` is the kernel width in residual units: Huber weights
    ``min(1, k/|r|)`` with ``k = 1.345 scale``; Tukey's biweight
    ``(1 - (r/c)^2)^2`` inside ``c = 4.685 scale``, 0 outside (the usual 95 %
    efficiency constants for a unit-variance Gaussian).
    """
    r = np.abs(residual)
    if kernel == "none":
        return np.ones_like(r)
    if kernel == "huber":
        k = 1.345 * scale
        return np.minimum(1.0, k / np.maximum(r, 1e-300))
    c = 4.685 * scale
    return np.where(r < c, (1.0 - (r / c) ** 2) ** 2, 0.0)


# -- the closed-form fit --------------------------------------------------------------


def kabsch(source, target, weights=None, *, scale: bool = False
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rotation, translation (and scale) of corresponding 3D points.

    Kabsch's fit (Umeyama's with ``scale``), always a proper rotation: the
    package's one similarity fit,
    :func:`d3dfacs.geometry.procrustes.align_rigid`, with 3D-only checks.

    Parameters
    ----------
    source, target : (n, 3) float arrays, mm (any one unit)
        Corresponding points, ``n >= 3`` not all collinear for a unique answer.
    weights : (n,) float array, optional
        Non-negative per-point weights.
    scale : bool
        Also fit an isotropic scale (two scans in different units).

    Returns
    -------
    R : (3, 3) float64, ``det R = +1``
    t : (3,) float64, target units
    s : float
        Such that ``target ~ s * source @ R.T + t``; 1 unless ``scale``.
    """
    source = check_points(source, "source")
    target = check_points(target, "target")
    if source.shape != target.shape:
        raise ParameterError(f"source and target must have the same shape, got {source.shape} "
                             f"and {target.shape}")
    if len(source) < 3:
        raise ParameterError(f"kabsch needs at least 3 point pairs, got {len(source)}")
    return align_rigid(source, target, scaling=scale, weights=weights)


# -- ICP -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RigidResult:
    """The outcome of a rigid surface alignment.

    Attributes
    ----------
    R : (3, 3) float64
        Rotation such that ``source @ R.T + t`` lies on the target.
    t : (3,) float64, mm
    rmse_mm : float
        Root-mean-square point-to-plane distance over the inlier matches.
    n_iterations : int
    inlier_fraction : float
        Fraction of referenced source vertices kept as matches at the end.
    converged : bool
    """

    R: np.ndarray
    t: np.ndarray
    rmse_mm: float
    n_iterations: int
    inlier_fraction: float
    converged: bool

    def apply(self, points) -> np.ndarray:
        """``points @ R.T + t`` for ``(n, 3)`` mm positions."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t


def _point_to_plane_step(p, q, n, w) -> tuple[np.ndarray, np.ndarray]:
    """Small-angle Gauss-Newton step ``(rotvec, t)`` minimising
    ``sum w (n . (p + omega x p + t - q))^2`` (Chen & Medioni 1992)."""
    jac = np.hstack([np.cross(p, n), n])          # d residual / d (omega, t)
    res = np.einsum("ij,ij->i", n, p - q)
    lhs = jac.T @ (jac * w[:, None])
    rhs = -jac.T @ (w * res)
    step = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return step[:3], step[3:]


def icp_point_to_plane(source_vertices, source_faces, target_vertices, target_faces, *,
                       init: tuple[np.ndarray, np.ndarray] | None = None,
                       max_iterations: int = 50, robust: str = "huber",
                       reject_mm: float = 10.0, normal_angle_deg: float = 60.0,
                       tol_mm: float = 1e-5) -> RigidResult:
    """Robust point-to-plane ICP of one mesh onto another.

    Each iteration matches every referenced source vertex to its nearest
    target vertex (a k-d tree), drops matches farther than ``reject_mm``,
    matches whose normals differ by more than ``normal_angle_deg`` (the
    other side of a thin part) and matches on the target's boundary (a
    point over a hole snaps to its rim), weights the rest by an M-estimator
    of the point-to-plane residual (scale: 1.4826 x its median absolute
    value) and takes one linearised point-to-plane step, re-orthonormalised
    through the exact rotation of the step's rotation vector.

    Parameters
    ----------
    source_vertices : (n, 3) float, mm
    source_faces : (m, 3) int
    target_vertices : (k, 3) float, mm
    target_faces : (l, 3) int
    init : (R (3, 3), t (3,)), optional
        Starting transform (the identity by default); ICP is local, so it
        needs a start within roughly 10-20 degrees and a fraction of the
        object's size.
    max_iterations : int, >= 1
    robust : {"huber", "tukey", "none"}
    reject_mm : float, > 0
        Largest accepted match distance, mm.
    normal_angle_deg : float in (0, 180]
    tol_mm : float, > 0
        Stop when no vertex moves by more than this between iterations
        (bounded by the step's rotation times the source radius plus its
        translation).

    Returns
    -------
    RigidResult

    Notes
    -----
    Cost per iteration: one k-d tree query of ``n`` points (``O(n log k)``)
    and a 6x6 solve; the tree is built once.
    """
    src, src_faces = check_mesh(source_vertices, source_faces, "source")
    tgt, tgt_faces = check_mesh(target_vertices, target_faces, "target")
    if robust not in ROBUST_KERNELS:
        raise ParameterError(f"robust must be one of {', '.join(ROBUST_KERNELS)}, got {robust!r}")
    if int(max_iterations) < 1:
        raise ParameterError(f"max_iterations must be >= 1, got {max_iterations}")
    reject_mm = _positive(reject_mm, "reject_mm")
    tol_mm = _positive(tol_mm, "tol_mm")
    cos_limit = np.cos(np.radians(_angle(normal_angle_deg, "normal_angle_deg")))
    R, t = (np.eye(3), np.zeros(3)) if init is None else _check_init(init)

    src_normals, _, referenced = surface_facts(src, src_faces)
    tgt_normals, tgt_boundary, tgt_referenced = surface_facts(tgt, tgt_faces)
    tgt_ids = np.flatnonzero(tgt_referenced)
    tree = cKDTree(tgt[tgt_ids])
    pts, nrm = src[referenced], src_normals[referenced]
    radius = float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))

    converged, rmse, inliers, iteration = False, np.inf, 0.0, 0
    for iteration in range(1, int(max_iterations) + 1):
        p = pts @ R.T + t
        dist, idx = tree.query(p, distance_upper_bound=reject_mm)
        keep = np.isfinite(dist)
        j = tgt_ids[np.where(keep, idx, 0)]
        keep &= ~tgt_boundary[j]
        keep &= np.einsum("ij,ij->i", nrm @ R.T, tgt_normals[j]) >= cos_limit
        inliers = float(keep.mean())
        if keep.sum() < 6:
            break
        p, q, n = p[keep], tgt[j[keep]], tgt_normals[j[keep]]
        res = np.einsum("ij,ij->i", n, p - q)
        rmse = float(np.sqrt(np.mean(res ** 2)))
        mad = 1.4826 * float(np.median(np.abs(res)))
        w = robust_weights(res, robust, max(mad, 1e-9 * max(radius, 1.0)))
        omega, dt = _point_to_plane_step(p, q, n, w)
        dR = Rotation.from_rotvec(omega).as_matrix()
        R, t = dR @ R, dR @ t + dt
        if np.linalg.norm(omega) * radius + np.linalg.norm(dt) < tol_mm:
            converged = True
            break
    return RigidResult(R=R, t=t, rmse_mm=rmse, n_iterations=iteration,
                       inlier_fraction=inliers, converged=converged)


def _check_init(init) -> tuple[np.ndarray, np.ndarray]:
    try:
        R, t = init
    except (TypeError, ValueError):
        raise ParameterError("init must be a pair (R (3, 3), t (3,))") from None
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ParameterError(f"init must be a finite pair (R (3, 3), t (3,)), got shapes "
                             f"{R.shape} and {t.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise ParameterError("init R must be a proper rotation (R R^T = I, det R = +1)")
    return R, t


def rigid_align(source_vertices, source_faces, target_vertices, target_faces,
                source_landmarks=None, target_landmarks=None, **params) -> RigidResult:
    """Landmark Kabsch fit (when landmarks are given), then ICP refinement.

    Parameters
    ----------
    source_vertices, source_faces, target_vertices, target_faces
        The two meshes, mm (see :func:`icp_point_to_plane`).
    source_landmarks, target_landmarks : (L, 3) float, mm, optional
        Corresponding landmark positions (``L >= 3``), both or neither. They
        give the start, so that ICP can refine any initial head pose.
    **params
        Passed to :func:`icp_point_to_plane` (``init`` is not allowed with
        landmarks: they define it).

    Returns
    -------
    RigidResult
    """
    if (source_landmarks is None) != (target_landmarks is None):
        raise ParameterError("give both source_landmarks and target_landmarks, or neither")
    if source_landmarks is not None:
        if "init" in params:
            raise ParameterError("init and landmarks both define the start; give one")
        R, t, _ = kabsch(source_landmarks, target_landmarks)
        params["init"] = (R, t)
    return icp_point_to_plane(source_vertices, source_faces, target_vertices, target_faces,
                              **params)
