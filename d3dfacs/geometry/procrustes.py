"""Rigid and similarity Procrustes alignment of meshes in correspondence.

The paper's Step 5 (Section 4.3): once every frame is a registered mesh with
the same vertices, head pose is removed by Procrustes analysis before the
PCA models of Step 6 are built.

Poses are 4x4 homogeneous matrices acting on column vectors. The pose of a
frame is the transform *removed* by alignment, so that::

    raw = apply_pose(aligned, pose)      # raw_i = s R aligned_i + t
    aligned = remove_pose(raw, pose)

Everything works on ``(n_vertices, 3)`` millimetre arrays; the generalised
(many-frame) analysis streams blocks of frames so that a corpus of ~47K
frames x 30K vertices is never held in memory at once.
"""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from ..errors import ParameterError
from .pca import iter_blocks

__all__ = ["align_rigid", "align_batch", "pose_matrix", "apply_pose", "remove_pose",
           "generalised_procrustes", "GPAResult", "iter_blocks", "robust_procrustes",
           "rotation_angle_deg", "vertex_residual_mm"]


def _check_points(name: str, points: np.ndarray, dims: tuple[int, ...] = (3,)) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 2 or points.shape[-1] not in dims:
        wanted = " or ".join(map(str, dims))
        raise ParameterError(f"{name} must have shape (..., n_points, {wanted}), got "
                             f"{points.shape}")
    return points


def _normalised_weights(weights, n: int) -> np.ndarray | None:
    if weights is None:
        return None
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (n,):
        raise ParameterError(f"weights must have shape ({n},), got {weights.shape}")
    if np.any(weights < 0) or not np.isfinite(weights).all() or weights.sum() <= 0:
        raise ParameterError("weights must be finite, non-negative and not all zero")
    return weights / weights.sum()


def align_batch(source: np.ndarray, target: np.ndarray, *, scaling: bool = False,
                weights: np.ndarray | None = None, reflection: bool = False
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best rotation (and scale) taking each source frame onto the target.

    The one similarity (Procrustes) fit of the package, for 2D landmarks
    and 3D meshes alike. Umeyama's closed form (IEEE PAMI 13(4), 1991): the
    rotation comes from the SVD of the ``D x D`` cross-covariance, with the
    smallest singular value's sign flipped when needed so that no
    reflection is returned (unless ``reflection``).

    Parameters
    ----------
    source : (frames, n, D) or (n, D) float array, D = 2 or 3 (px or mm)
    target : (n, D) or (frames, n, D) float array
    scaling : bool
        Also fit an isotropic scale (similarity transform).
    weights : (n,) float array, optional
        Non-negative per-point weights (for example to down-weight the
        neck or the hair line).
    reflection : bool
        Allow an improper orthogonal matrix (``det R = -1``) where it fits
        better; by default ``R`` is always a rotation.

    Returns
    -------
    R : (frames, D, D) float64
    t : (frames, D) float64
    s : (frames,) float64
        Such that ``target ~ s * source @ R.T + t`` for every frame; ``s`` is 1
        unless ``scaling`` (0 for a source with all points equal).
    """
    source = _check_points("source", source, (2, 3))
    target = _check_points("target", target, (source.shape[-1],))
    if source.ndim == 2:
        source = source[None]
    n = source.shape[-2]
    if target.shape[-2] != n:
        raise ParameterError(f"source has {n} points but target has {target.shape[-2]}")
    if target.ndim == 2:
        target = target[None]
    if target.shape[0] not in (1, source.shape[0]):
        raise ParameterError(f"{source.shape[0]} source frames but {target.shape[0]} targets")
    w = _normalised_weights(weights, n)
    if w is None:
        mu_s = source.mean(axis=-2)
        mu_t = target.mean(axis=-2)
    else:
        mu_s = w @ source
        mu_t = w @ target
    src = source - mu_s[:, None, :]
    tgt = target - mu_t[:, None, :]
    wsrc = src if w is None else src * w[:, None]
    # cov[f] = sum_n tgt_n src_n^T (divided by n for the unweighted case); a
    # single target broadcasts over the frames. matmul, not einsum: BLAS, ~5x.
    cov = np.matmul(np.swapaxes(tgt, -1, -2), wsrc)
    if w is None:
        cov /= n
    u, sigma, vt = np.linalg.svd(cov)
    d = np.ones_like(sigma)
    if not reflection:
        sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
        sign[sign == 0] = 1.0
        d[:, -1] = sign
    rotation = np.einsum("fij,fj,fjk->fik", u, d, vt)
    if scaling:
        var_s = np.einsum("fni,fni->f", wsrc, src)
        if w is None:
            var_s /= n
        scale = np.einsum("fj,fj->f", sigma, d) / np.where(var_s > 0, var_s, 1.0)
    else:
        scale = np.ones(source.shape[0])
    translation = mu_t - scale[:, None] * np.einsum("fij,fj->fi", rotation, mu_s)
    return rotation, translation, scale


def align_rigid(source: np.ndarray, target: np.ndarray, *, scaling: bool = False,
                weights: np.ndarray | None = None, reflection: bool = False
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """Best rigid (or similarity) transform of one point set onto another.

    Parameters
    ----------
    source, target : (n, D) float arrays, D = 2 or 3 (px or mm)
        Corresponding points.
    scaling : bool
        Also fit an isotropic scale.
    weights : (n,) float array, optional
    reflection : bool
        Allow a reflection (see :func:`align_batch`).

    Returns
    -------
    R : (D, D) float64
        A proper rotation (``det R = +1``) unless ``reflection``.
    t : (D,) float64
    s : float
        Such that ``target ~ s * source @ R.T + t``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = rng.normal(size=(50, 3))
    >>> R, t, s = align_rigid(a, a + [1.0, 2.0, 3.0])
    >>> np.round(t, 6).tolist(), round(s, 6)
    ([1.0, 2.0, 3.0], 1.0)
    """
    source = _check_points("source", source, (2, 3))
    target = _check_points("target", target, (source.shape[-1],))
    if source.ndim != 2 or target.shape != source.shape:
        raise ParameterError(f"source and target must both be (n, {source.shape[-1]}); got "
                             f"{source.shape} and {target.shape}")
    R, t, s = align_batch(source, target, scaling=scaling, weights=weights,
                          reflection=reflection)
    return R[0], t[0], float(s[0])


def pose_matrix(R: np.ndarray, t: np.ndarray, s: np.ndarray | float = 1.0) -> np.ndarray:
    """4x4 homogeneous matrices ``[[s R, t], [0, 1]]`` from batched parts."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R * s[..., None, None]
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _invert_similarity(poses: np.ndarray) -> np.ndarray:
    sR = poses[..., :3, :3]
    scale2 = np.einsum("...ij,...ij->...", sR, sR) / 3.0  # ||sR||_F^2 = 3 s^2
    inv_sR = np.swapaxes(sR, -1, -2) / scale2[..., None, None]
    out = np.zeros_like(poses)
    out[..., :3, :3] = inv_sR
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", inv_sR, poses[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply_pose(shapes: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Put a pose back on aligned shapes: ``s R x + t`` per frame.

    Parameters
    ----------
    shapes : (n, 3) or (frames, n, 3) float array, mm
    poses : (4, 4) or (frames, 4, 4) float array
        Similarity transforms, as :func:`generalised_procrustes` returns.

    Returns
    -------
    array of the broadcast shape, float64 (float32 input stays float32)
    """
    shapes = np.asarray(shapes)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[-2:] != (4, 4):
        raise ParameterError(f"poses must have shape (..., 4, 4), got {poses.shape}")
    out = shapes @ np.swapaxes(poses[..., :3, :3], -1, -2) + poses[..., None, :3, 3]
    return out.astype(np.result_type(shapes.dtype, np.float32), copy=False)


def remove_pose(shapes: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Undo :func:`apply_pose`: bring posed shapes into the common frame."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[-2:] != (4, 4):
        raise ParameterError(f"poses must have shape (..., 4, 4), got {poses.shape}")
    return apply_pose(shapes, _invert_similarity(poses))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of each rotation matrix in degrees (0 for the identity).

    Uses ``atan2(|skew|, trace-1)`` so that small angles are not lost to
    the rounding of ``arccos`` near 1.
    """
    R = np.asarray(R, dtype=np.float64)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    trace = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1), trace - 1.0))


# -- streaming ------------------------------------------------------------

@dataclass
class GPAResult:
    """The outcome of :func:`generalised_procrustes`.

    Attributes
    ----------
    mean_mm : (n, 3) float64
        The Procrustes mean shape, centred on the origin.
    poses : (frames, 4, 4) float64
        The pose removed from each frame (``raw = apply_pose(aligned, pose)``).
    aligned : (frames, n, 3) array or None
        The aligned frames, when an output was given or the input was an
        in-memory numpy array.
    rms_before_mm : (frames,) float64
        RMS vertex distance of each raw frame to the mean, before alignment.
    rms_after_mm : (frames,) float64
        The same after alignment: what is left is non-rigid deformation.
    n_iterations : int
    converged : bool
    scaling : bool
    """

    mean_mm: np.ndarray
    poses: np.ndarray
    aligned: object
    rms_before_mm: np.ndarray
    rms_after_mm: np.ndarray
    n_iterations: int
    converged: bool
    scaling: bool

    @property
    def n_frames(self) -> int:
        return int(self.poses.shape[0])


def _rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1), axis=-1))


def generalised_procrustes(shapes, *, scaling: bool = False, max_iter: int = 20,
                           tol: float = 1e-6, weights: np.ndarray | None = None,
                           reference: np.ndarray | None = None, block_size: int = 256,
                           out=None) -> GPAResult:
    """Generalised Procrustes analysis, streaming over blocks of frames.

    Each iteration aligns every frame to the current mean and accumulates
    the new mean block by block, so memory is ``O(block_size x n)`` however
    many frames there are. The new mean is re-centred and rigidly aligned
    to the previous one (which fixes the free global rotation), and in
    similarity mode rescaled to the reference's size (which stops the mean
    from shrinking towards zero).

    Parameters
    ----------
    shapes : (frames, n, 3) array-like, or callable
        A numpy or Zarr array (read ``block_size`` frames at a time), or a
        callable returning a fresh iterator of ``(b, n, 3)`` blocks each
        time it is called (it is called ``n_iterations + 1`` times).
    scaling : bool
        Similarity (rotation, translation and isotropic scale) instead of
        rigid alignment.
    max_iter : int
        Most mean-update iterations.
    tol : float, mm
        Stop when the mean moves by less than this RMS distance.
    weights : (n,) float array, optional
        Per-vertex weights of the alignment.
    reference : (n, 3) float array, optional
        The starting mean (the paper aligns to a neutral frame); defaults
        to the first frame.
    block_size : int
        Frames per block when ``shapes`` is an array.
    out : (frames, n, 3) writable array-like, optional
        Where to write the aligned frames (a Zarr array for a corpus). When
        omitted and ``shapes`` is a numpy array, a float32 array is
        returned; otherwise aligned frames are not kept.

    Returns
    -------
    GPAResult
    """
    if max_iter < 1:
        raise ParameterError(f"max_iter must be >= 1, got {max_iter}")
    if not tol >= 0:
        raise ParameterError(f"tol must be >= 0, got {tol}")
    in_memory = isinstance(shapes, np.ndarray) or (
        not callable(shapes) and not hasattr(shapes, "shape"))
    if in_memory and not isinstance(shapes, np.ndarray):
        shapes = np.asarray(shapes, dtype=np.float32)
    blocks = iter_blocks(shapes, block_size)

    if reference is None:
        first = next(iter(blocks()), None)
        if first is None or len(first) == 0:
            raise ParameterError("generalised_procrustes needs at least one frame")
        reference = first[0]
    mean = _check_points("reference", reference).copy()
    if mean.ndim != 2:
        raise ParameterError(f"reference must be (n, 3), got {mean.shape}")
    w = _normalised_weights(weights, mean.shape[0])

    def centre(x: np.ndarray) -> np.ndarray:
        return x - (x.mean(axis=0) if w is None else w @ x)

    def size(x: np.ndarray) -> float:
        return float(np.sqrt(np.sum((x ** 2) * (1.0 if w is None else w[:, None]))))

    mean = centre(mean)
    target_size = size(mean)
    converged = False
    n_iterations = 0
    for n_iterations in range(1, max_iter + 1):
        total = np.zeros_like(mean)
        count = 0
        for block in blocks():
            block = _check_points("shapes block", block)
            R, t, s = align_batch(block, mean, scaling=scaling, weights=weights)
            aligned = s[:, None, None] * (block @ np.swapaxes(R, -1, -2)) + t[:, None, :]
            total += aligned.sum(axis=0)
            count += block.shape[0]
        new_mean = centre(total / count)
        R, _, _ = align_rigid(new_mean, mean, weights=weights)
        new_mean = new_mean @ R.T
        if scaling and size(new_mean) > 0:
            new_mean *= target_size / size(new_mean)
        shift = float(_rms(new_mean, mean))
        mean = new_mean
        if shift < tol:
            converged = True
            break

    if out is None and in_memory:
        out = np.empty(shapes.shape, dtype=np.float32)
    poses, before, after = [], [], []
    start = 0
    for block in blocks():
        block = _check_points("shapes block", block)
        R, t, s = align_batch(block, mean, scaling=scaling, weights=weights)
        aligned = s[:, None, None] * (block @ np.swapaxes(R, -1, -2)) + t[:, None, :]
        poses.append(_invert_similarity(pose_matrix(R, t, s)))
        before.append(_rms(block, mean))
        after.append(_rms(aligned, mean))
        if out is not None:
            out[start:start + len(block)] = aligned.astype(np.float32)
        start += len(block)
    return GPAResult(mean_mm=mean, poses=np.concatenate(poses), aligned=out,
                     rms_before_mm=np.concatenate(before), rms_after_mm=np.concatenate(after),
                     n_iterations=n_iterations, converged=converged, scaling=scaling)


def vertex_residual_mm(shapes, result: GPAResult, *, block_size: int = 256) -> np.ndarray:
    """Mean distance of each vertex, after alignment, from the Procrustes mean.

    Parameters
    ----------
    shapes : the frames given to :func:`generalised_procrustes`
    result : its :class:`GPAResult`

    Returns
    -------
    (n,) float64, mm
        Large where the face deforms (mouth, jaw), small where it is rigid.
    """
    total = np.zeros(result.mean_mm.shape[0])
    start = 0
    for block in iter_blocks(shapes, block_size)():
        block = _check_points("shapes block", block)
        aligned = remove_pose(block, result.poses[start:start + len(block)])
        total += np.linalg.norm(aligned - result.mean_mm, axis=-1).sum(axis=0)
        start += len(block)
    return total / max(start, 1)


def robust_procrustes(shapes, *, scaling: bool = False, max_iter: int = 20,
                      rigid_fraction: float = 0.3, reweight_iter: int = 2,
                      block_size: int = 256, out=None) -> tuple[GPAResult, np.ndarray]:
    """GPA whose pose is fitted on the face's most rigid vertices.

    Expression (a jaw drop, a smile) pulls an unweighted rigid fit: the
    head seems to rotate when only the jaw moves. After a first GPA, the
    ``rigid_fraction`` of vertices with the smallest mean residual
    (:func:`vertex_residual_mm`; the forehead and nose, typically) get
    weight 1 and the rest 0, and GPA is run again from the previous mean;
    ``reweight_iter`` times. On the synthetic corpus this halves the error of
    the recovered head rotation (measured in ``tests/test_model_transforms.py``).

    Returns
    -------
    (GPAResult, weights (n,))
    """
    if not 0 < rigid_fraction <= 1:
        raise ParameterError(f"rigid_fraction must be in (0, 1], got {rigid_fraction}")
    reweight_iter = reweight_iter if rigid_fraction < 1 else 0
    result = generalised_procrustes(shapes, scaling=scaling, max_iter=max_iter,
                                    block_size=block_size,
                                    out=None if reweight_iter else out)
    weights = np.ones(result.mean_mm.shape[0])
    for i in range(reweight_iter):
        residual = vertex_residual_mm(shapes, result, block_size=block_size)
        weights = (residual <= np.quantile(residual, rigid_fraction)).astype(np.float64)
        result = generalised_procrustes(shapes, scaling=scaling, max_iter=max_iter,
                                        weights=weights, reference=result.mean_mm,
                                        block_size=block_size,
                                        out=out if i == reweight_iter - 1 else None)
    return result, weights
