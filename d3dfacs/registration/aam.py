"""Active Appearance Model (the paper's eqs. 1-2; Cootes, Edwards & Taylor 2001).

Building (:func:`build_aam`):

1. Similarity generalised Procrustes analysis of the training landmarks.
2. A reference frame: the mean shape scaled so that its larger extent is
   ``reference_scale`` px, triangulated (Delaunay of the mean shape unless
   ``triangles`` is given) and rasterised once with
   :func:`d3dfacs.geometry.raster.rasterise_faces`; every covered reference pixel
   keeps its face and barycentric weights, so a piecewise-affine warp for a
   new landmark set is one barycentric combination per pixel plus a
   bilinear lookup.
3. Shape PCA ``l = l_mean + P_l b_l`` (in the reference frame), appearance
   PCA ``g = g_mean + P_g b_g`` on grey-level texture sampled inside the
   landmarks and normalised to zero mean and unit variance.
4. The combined model: ``b = [W b_l; b_g]`` with ``W = r I``,
   ``r^2 = total appearance variance / total shape variance``, and its PCA
   ``b = Q c``, giving eq. 1: ``l = l_mean + P_l W^-1 Q_l c``,
   ``g = g_mean + P_g Q_g c`` (Cootes' ``W^-1``; the paper prints ``W``).

Fitting (:func:`fit_aam`) minimises eq. 2, the error between the texture
``g_l`` sampled inside the current landmarks and its best reconstruction by
the appearance model, ``(I - P_g P_g^T)(g_l - g_mean)``, over the combined
parameters ``c`` plus a similarity pose, with Levenberg-Marquardt
(``scipy.optimize.least_squares``) and an analytic Jacobian from image
gradients. A Gaussian prior on ``c`` (extra residual rows) keeps models
trained on 2-3 frames stable. Textures are sampled from the pyramid level
whose resolution best matches the reference frame, which avoids aliasing
when the face spans far more pixels than the reference frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numba
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import Delaunay

from ..errors import ParameterError
from ..geometry.pca import dense_pca
from ..geometry.procrustes import align_rigid
from ..geometry.raster import rasterise_faces

_MARGIN_PX = 2.0


@dataclass(frozen=True)
class AAM:
    """A trained Active Appearance Model.

    Attributes
    ----------
    reference_shape : (n_landmarks, 2) float64
        Mean shape in the reference frame, ``(x, y)`` px.
    triangles : (n_triangles, 3) int64
    reference_size : (rows, cols)
    pixel_faces : (n_pixels,) int64
        Reference triangle of each modelled pixel.
    pixel_barycentric : (n_pixels, 3) float64
    pixel_rc : (n_pixels, 2) int64
        ``(row, col)`` of each modelled pixel in the reference frame.
    shape_modes : (2 n_landmarks, k_l) float64
        Orthonormal shape modes ``P_l`` (x, y interleaved).
    shape_variances : (k_l,) float64, px^2
    appearance_mean : (n_pixels,) float64
    appearance_modes : (n_pixels, k_g) float64
    appearance_variances : (k_g,) float64
    shape_weight : float
        ``r`` of ``W = r I``.
    combined_modes : (k_l + k_g, k_c) float64
        ``Q``.
    combined_variances : (k_c,) float64
    training_params : (n_samples, k_c) float64
        ``c`` of each training sample.
    """

    reference_shape: np.ndarray
    triangles: np.ndarray
    reference_size: tuple[int, int]
    pixel_faces: np.ndarray
    pixel_barycentric: np.ndarray
    pixel_rc: np.ndarray
    shape_modes: np.ndarray
    shape_variances: np.ndarray
    appearance_mean: np.ndarray
    appearance_modes: np.ndarray
    appearance_variances: np.ndarray
    shape_weight: float
    combined_modes: np.ndarray
    combined_variances: np.ndarray
    training_params: np.ndarray
    sampling: np.ndarray = field(repr=False, default=None)

    @property
    def n_landmarks(self) -> int:
        return self.reference_shape.shape[0]

    @property
    def n_params(self) -> int:
        """Number of combined parameters ``c``."""
        return self.combined_modes.shape[1]

    @property
    def shape_from_params(self) -> np.ndarray:
        """``P_l W^-1 Q_l``: (2 n_landmarks, k_c), shape change per unit ``c``."""
        k_l = self.shape_modes.shape[1]
        return self.shape_modes @ self.combined_modes[:k_l] / self.shape_weight

    def shape_instance(self, params: np.ndarray) -> np.ndarray:
        """Landmarks in the reference frame for combined parameters ``c`` (eq. 1)."""
        offset = self.shape_from_params @ np.asarray(params, np.float64)
        return self.reference_shape + offset.reshape(-1, 2)

    def appearance_instance(self, params: np.ndarray) -> np.ndarray:
        """Normalised texture ``g`` for combined parameters ``c`` (eq. 1)."""
        k_l = self.shape_modes.shape[1]
        return self.appearance_mean + self.appearance_modes @ (
            self.combined_modes[k_l:] @ np.asarray(params, np.float64))


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_aam`.

    Attributes
    ----------
    landmarks : (n_landmarks, 2) float64, px
    params : (k_c,) float64
        Combined parameters ``c``.
    pose : (4,) float64
        Similarity ``(a, b, tx, ty)``: ``x' = a x - b y + tx``,
        ``y' = b x + a y + ty`` applied to the centred model shape.
    residual : float
        RMS of the eq. 2 texture residual (normalised grey levels; 0 is a
        perfect reconstruction, ~1 is no better than noise).
    n_iterations : int
        Residual evaluations used.
    converged : bool
        The optimiser met a tolerance before ``max_nfev``.
    params_sigma : float
        Largest ``|c_j| / sqrt(variance_j)``.
    """

    landmarks: np.ndarray
    params: np.ndarray
    pose: np.ndarray
    residual: float
    n_iterations: int
    converged: bool
    params_sigma: float


# --- sampling ---------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _bilinear(image, points, out):
    # image (H, W, C) float32; points (m, 2) (x, y); clamps to the border.
    # A non-finite point (a diverged pose) samples NaN: min/max keep NaN,
    # and int(NaN) is undefined (it read past the image on x86).
    height, width, channels = image.shape
    for i in range(points.shape[0]):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1])):
            for k in range(channels):
                out[i, k] = np.nan
            continue
        x = min(max(points[i, 0], 0.0), width - 1.0)
        y = min(max(points[i, 1], 0.0), height - 1.0)
        x0 = min(int(x), width - 2) if width > 1 else 0
        y0 = min(int(y), height - 2) if height > 1 else 0
        fx = x - x0
        fy = y - y0
        x1 = min(x0 + 1, width - 1)
        y1 = min(y0 + 1, height - 1)
        for k in range(channels):
            top = image[y0, x0, k] * (1 - fx) + image[y0, x1, k] * fx
            bottom = image[y1, x0, k] * (1 - fx) + image[y1, x1, k] * fx
            out[i, k] = top * (1 - fy) + bottom * fy


def sample_bilinear(image: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Exact (unquantised) bilinear lookup, clamped at the border.

    Parameters
    ----------
    image : (rows, cols[, channels]) float
    points_px : (m, 2) float ``(x, y)``

    Returns
    -------
    (m[, channels]) float32
    """
    image = np.asarray(image, np.float32)
    flat = image.ndim == 2
    work = np.ascontiguousarray(image[..., None] if flat else image)
    out = np.empty((len(points_px), work.shape[2]), np.float32)
    _bilinear(work, np.ascontiguousarray(points_px, np.float64), out)
    return out[:, 0] if flat else out


def _gray_float(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = (cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
                 if image.dtype == np.uint8 else image @ np.array([0.299, 0.587, 0.114]))
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    elif image.ndim != 2:
        raise ParameterError(f"image: expected (rows, cols[, 3]), got shape {image.shape}")
    # uint8 is scaled to [0, 1]; float images are taken to be in [0, 1].
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    return image.astype(np.float32)


class _Pyramid:
    """Grey-level pyramid with gradients, built lazily per level."""

    def __init__(self, image: np.ndarray):
        self.levels = [_gray_float(image)]
        self.stacks: dict[int, np.ndarray] = {}
        self.shape = self.levels[0].shape

    def stack(self, level: int) -> np.ndarray:
        while len(self.levels) <= level:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        if level not in self.stacks:
            g = self.levels[level]
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
            self.stacks[level] = np.ascontiguousarray(np.stack([g, gx, gy], axis=-1))
        return self.stacks[level]


def _level_for_scale(scale: float, image_shape, max_level: int = 4) -> int:
    # pyrDown halves the resolution; pick the level where one reference
    # pixel spans 1-2 image pixels.
    level = int(np.floor(np.log2(max(scale, 1.0))))
    smallest = min(image_shape)
    while level > 0 and smallest / 2 ** level < 16:
        level -= 1
    return int(np.clip(level, 0, max_level))


def _sampling_matrix(aam_faces, barycentric, triangles, n_landmarks) -> np.ndarray:
    # (n_pixels, n_landmarks): sample positions = matrix @ landmarks.
    matrix = np.zeros((len(aam_faces), n_landmarks))
    corners = triangles[aam_faces]
    rows = np.arange(len(aam_faces))
    for k in range(3):
        np.add.at(matrix, (rows, corners[:, k]), barycentric[:, k])
    return matrix


def _normalise_texture(g: np.ndarray) -> tuple[np.ndarray, float, float]:
    mean = float(g.mean())
    std = float(g.std())
    std = max(std, 1e-6)
    return (g - mean) / std, mean, std


def sample_texture(aam: AAM, image: np.ndarray, landmarks: np.ndarray, *,
                   level: int | None = None) -> np.ndarray:
    """Shape-normalised, photometrically normalised texture ``g_l``.

    Parameters
    ----------
    aam : AAM
    image : (rows, cols[, 3]) image
    landmarks : (n_landmarks, 2) float px
    level : int, optional
        Pyramid level; default chosen from the landmarks' scale.

    Returns
    -------
    (n_pixels,) float64
    """
    pyramid = image if isinstance(image, _Pyramid) else _Pyramid(image)
    landmarks = np.asarray(landmarks, np.float64)
    if level is None:
        level = _level_for_scale(_similarity_to(aam.reference_shape, landmarks)[1],
                                 pyramid.shape)
    positions = aam.sampling @ landmarks / 2 ** level
    g = sample_bilinear(pyramid.stack(level)[..., 0], positions).astype(np.float64)
    return _normalise_texture(g)[0]


def warp_to_reference(aam: AAM, image: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Piecewise-affine warp of ``image`` into the reference frame (for display).

    Returns
    -------
    (ref_rows, ref_cols[, channels]) of ``image``'s dtype; 0 outside the
    modelled region. Uses ``cv2.remap`` on the per-pixel sample positions.
    """
    rows, cols = aam.reference_size
    positions = aam.sampling @ np.asarray(landmarks, np.float64)
    map_x = np.full((rows, cols), -1e4, np.float32)
    map_y = np.full((rows, cols), -1e4, np.float32)
    map_x[aam.pixel_rc[:, 0], aam.pixel_rc[:, 1]] = positions[:, 0]
    map_y[aam.pixel_rc[:, 0], aam.pixel_rc[:, 1]] = positions[:, 1]
    return cv2.remap(np.asarray(image), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# --- Procrustes -------------------------------------------------------------

def _similarity_to(source: np.ndarray, target: np.ndarray):
    """Least-squares similarity ``target ~ a x - b y + t`` of centred ``source``.

    Returns ``(pose (a, b, tx, ty), scale)`` where the source is centred on
    its own centroid first (so ``(tx, ty)`` is the target's centroid).
    The fit is :func:`d3dfacs.geometry.procrustes.align_rigid` (no reflection).
    """
    R, _, scale = align_rigid(source, target, scaling=True)
    centre = np.asarray(target, np.float64).mean(axis=0)
    return np.array([scale * R[0, 0], scale * R[1, 0], centre[0], centre[1]]), scale


def _apply_pose(pose: np.ndarray, centred: np.ndarray) -> np.ndarray:
    a, b, tx, ty = pose
    return np.stack([a * centred[:, 0] - b * centred[:, 1] + tx,
                     b * centred[:, 0] + a * centred[:, 1] + ty], axis=1)


def _invert_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    a, b, tx, ty = pose
    d = points - np.array([tx, ty])
    inv = 1.0 / (a * a + b * b)
    return np.stack([(a * d[:, 0] + b * d[:, 1]) * inv,
                     (-b * d[:, 0] + a * d[:, 1]) * inv], axis=1)


def procrustes_align(shapes: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Similarity generalised Procrustes analysis.

    Parameters
    ----------
    shapes : (n_samples, n_landmarks, 2) float

    Returns
    -------
    aligned : (n_samples, n_landmarks, 2) float64
        Every shape aligned to the mean (centred, unit RMS radius frame).
    mean : (n_landmarks, 2) float64
        Centred, unit Frobenius norm.
    """
    shapes = np.asarray(shapes, np.float64)
    centred = shapes - shapes.mean(axis=1, keepdims=True)
    mean = centred[0] / np.linalg.norm(centred[0])
    aligned = centred
    for _ in range(iterations):
        aligned = np.stack([_apply_pose(_similarity_to(s, mean)[0], s - s.mean(0))
                            for s in centred])
        new_mean = aligned.mean(axis=0)
        new_mean = _apply_pose(_similarity_to(new_mean, mean)[0], new_mean - new_mean.mean(0))
        new_mean /= np.linalg.norm(new_mean)
        if np.max(np.abs(new_mean - mean)) < 1e-10:
            mean = new_mean
            break
        mean = new_mean
    aligned = np.stack([_apply_pose(_similarity_to(s, mean)[0], s - s.mean(0)) for s in centred])
    return aligned, mean


# --- building ---------------------------------------------------------------

def _pca(data: np.ndarray, keep: float):
    """PCA of (n_samples, n_features) rows by :func:`d3dfacs.geometry.pca.dense_pca`,
    keeping ``keep`` of the variance: ``(modes (n_features, k), variances (k,))``.

    No modes when there is no variance (fewer than 2 samples, or a total
    variance below ``1e-12`` of the data's squared scale); at most ``n - 1``
    modes, none below ``1e-12`` of the total (rounding, not data).
    """
    n = data.shape[0]
    empty = np.zeros((data.shape[1], 0)), np.zeros(0)
    if n < 2:
        return empty
    pca = dense_pca(data, variance_kept=min(keep, 1.0))
    total = pca.total_variance
    if total <= 1e-12 * max(1.0, np.abs(data).max()) ** 2:
        return empty
    k = min(pca.n_components, n - 1)
    kept = pca.eigenvalues[:k] > 1e-12 * total
    return pca.components[:k][kept].T, pca.eigenvalues[:k][kept]


def build_aam(images, landmarks, *, shape_variance: float = 0.98,
              appearance_variance: float = 0.98, combined_variance: float = 0.99,
              reference_scale: float = 64.0, triangles: np.ndarray | None = None) -> AAM:
    """Train an AAM from annotated images.

    Parameters
    ----------
    images : sequence of (rows, cols[, 3]) images
        uint8, or float in [0, 1].
    landmarks : (n_samples, n_landmarks, 2) float, px
        ``n_samples >= 2``.
    shape_variance, appearance_variance, combined_variance : float
        Fractions of variance kept by each PCA (with ``n`` samples at most
        ``n - 1`` modes exist).
    reference_scale : float
        Larger extent of the mean shape in the reference frame, px; ~60-80
        keeps fitting fast.
    triangles : (n_triangles, 3) int, optional
        Triangulation of the landmarks; default Delaunay of the mean shape.

    Returns
    -------
    AAM
    """
    landmarks = np.asarray(landmarks, np.float64)
    if landmarks.ndim != 3 or landmarks.shape[2] != 2:
        raise ParameterError(f"landmarks: expected (n_samples, n_landmarks, 2), "
                             f"got shape {landmarks.shape}")
    n_samples, n_landmarks = landmarks.shape[:2]
    if len(images) != n_samples:
        raise ParameterError(f"{len(images)} images but {n_samples} landmark sets")
    if n_samples < 2:
        raise ParameterError(f"an AAM needs at least 2 annotated images, got {n_samples}")
    if n_landmarks < 3 or not np.all(np.isfinite(landmarks)):
        raise ParameterError("landmarks must be finite, at least 3 per image")
    aligned, mean = procrustes_align(landmarks)
    # Reference frame: mean shape scaled to reference_scale and shifted in.
    extent = float(np.max(mean.max(0) - mean.min(0)))
    scale = reference_scale / extent
    reference = (mean - mean.min(0)) * scale + _MARGIN_PX
    size = (int(np.ceil(reference[:, 1].max() + _MARGIN_PX)) + 1,
            int(np.ceil(reference[:, 0].max() + _MARGIN_PX)) + 1)
    if triangles is None:
        triangles = Delaunay(reference).simplices
    triangles = np.asarray(triangles, np.int64)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.min() < 0 \
            or triangles.max() >= n_landmarks:
        raise ParameterError(f"triangles must be (n, 3) indices into {n_landmarks} landmarks")
    face_index, barycentric = rasterise_faces(reference, triangles, size)
    rr, cc = np.nonzero(face_index >= 0)
    pixel_faces = face_index[rr, cc].astype(np.int64)
    pixel_bary = barycentric[rr, cc]
    sampling = _sampling_matrix(pixel_faces, pixel_bary, triangles, n_landmarks)
    # Shape PCA in the reference frame's coordinates.
    centre = reference.mean(0)
    shapes_ref = aligned * scale + centre
    shape_modes, shape_vars = _pca(shapes_ref.reshape(n_samples, -1), shape_variance)
    # Appearance PCA on normalised grey texture.
    textures = []
    for image, points in zip(images, landmarks):
        pyramid = _Pyramid(image)
        level = _level_for_scale(_similarity_to(reference, points)[1], pyramid.shape)
        positions = sampling @ points / 2 ** level
        g = sample_bilinear(pyramid.stack(level)[..., 0], positions).astype(np.float64)
        textures.append(_normalise_texture(g)[0])
    textures = np.stack(textures)
    appearance_mean = textures.mean(0)
    appearance_modes, appearance_vars = _pca(textures, appearance_variance)
    # Combined model (eq. 1).
    b_l = (shapes_ref.reshape(n_samples, -1) - reference.reshape(1, -1)) @ shape_modes
    b_l -= b_l.mean(0)
    b_g = (textures - appearance_mean) @ appearance_modes
    total_l = float(shape_vars.sum())
    total_g = float(appearance_vars.sum())
    r = float(np.sqrt(total_g / total_l)) if total_l > 0 and total_g > 0 else 1.0
    b = np.concatenate([r * b_l, b_g], axis=1)
    if b.shape[1] == 0:
        q, c_vars = np.zeros((0, 0)), np.zeros(0)
    else:
        q, c_vars = _pca(b, combined_variance)
    # Use reference + mean of aligned shapes as the model's mean shape.
    mean_shape = shapes_ref.mean(0)
    return AAM(reference_shape=mean_shape, triangles=triangles, reference_size=size,
               pixel_faces=pixel_faces, pixel_barycentric=pixel_bary,
               pixel_rc=np.stack([rr, cc], 1).astype(np.int64),
               shape_modes=shape_modes, shape_variances=shape_vars,
               appearance_mean=appearance_mean, appearance_modes=appearance_modes,
               appearance_variances=appearance_vars, shape_weight=r,
               combined_modes=q, combined_variances=c_vars,
               training_params=b @ q if q.size else np.zeros((n_samples, 0)),
               sampling=sampling)


# --- fitting ----------------------------------------------------------------

def params_from_landmarks(aam: AAM, landmarks: np.ndarray,
                          image: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Combined parameters and pose that best explain ``landmarks``.

    The shape part is projected onto the model; the appearance part is
    taken from ``image`` when given (else the mean appearance).

    Returns
    -------
    params : (k_c,) float64
    pose : (4,) float64
    """
    landmarks = np.asarray(landmarks, np.float64)
    mean = aam.reference_shape
    pose, _ = _similarity_to(mean, landmarks)
    shape_ref = _invert_pose(pose, landmarks) + mean.mean(0)
    b_l = (shape_ref - mean).reshape(-1) @ aam.shape_modes
    if image is not None and aam.appearance_modes.shape[1]:
        g = sample_texture(aam, image, landmarks)
        b_g = (g - aam.appearance_mean) @ aam.appearance_modes
    else:
        b_g = np.zeros(aam.appearance_modes.shape[1])
    b = np.concatenate([aam.shape_weight * b_l, b_g])
    params = b @ aam.combined_modes if aam.combined_modes.size else np.zeros(0)
    return params, pose


def model_landmarks(aam: AAM, params: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Image landmarks ``(n_landmarks, 2)`` px for parameters and pose."""
    shape = aam.shape_instance(params)
    return _apply_pose(pose, shape - aam.reference_shape.mean(0))


def fit_aam(aam: AAM, image: np.ndarray, initial_landmarks: np.ndarray | None = None, *,
            initial_params: np.ndarray | None = None, initial_pose: np.ndarray | None = None,
            max_nfev: int = 40, prior_weight: float = 1.0, texture_noise: float = 0.1,
            method: str = "lm",
            level: int | None = None) -> FitResult:
    """Fit the AAM to an image by Levenberg-Marquardt on eq. 2.

    Parameters
    ----------
    aam : AAM
    image : (rows, cols[, 3]) image
    initial_landmarks : (n_landmarks, 2) float, optional
        Start (typically the previous frame's result); its parameters and
        pose come from :func:`params_from_landmarks`.
    initial_params, initial_pose : optional
        Start directly from a previous :class:`FitResult`'s ``params`` and
        ``pose`` (these take precedence over ``initial_landmarks``).
    max_nfev : int
        Residual evaluations allowed.
    prior_weight : float
        Multiplier of the Gaussian prior on ``c``. With 1 the cost is the
        negative log posterior ``sum(r^2) / texture_noise^2 + sum(c_j^2 /
        sigma_j^2)`` (``sigma_j^2`` the training variance of ``c_j``); use
        larger values to hold 2-3 sample models closer to their mean.
    texture_noise : float
        Expected per-pixel noise of the normalised texture (grey-level
        noise / texture contrast); sets the data term's weight.
    method : {"lm", "trf"}
    level : int, optional
        Pyramid level to sample; default from the starting pose's scale.

    Returns
    -------
    FitResult
    """
    if initial_params is None or initial_pose is None:
        if initial_landmarks is None:
            raise ParameterError("fit_aam needs initial_landmarks or initial_params + pose")
        params0, pose0 = params_from_landmarks(aam, initial_landmarks)
        if initial_params is not None:
            params0 = np.asarray(initial_params, np.float64)
        if initial_pose is not None:
            pose0 = np.asarray(initial_pose, np.float64)
    else:
        params0 = np.asarray(initial_params, np.float64)
        pose0 = np.asarray(initial_pose, np.float64)
    pyramid = image if isinstance(image, _Pyramid) else _Pyramid(image)
    if level is None:
        level = _level_for_scale(float(np.hypot(pose0[0], pose0[1])), pyramid.shape)
    stack = pyramid.stack(level)
    level_scale = 1.0 / 2 ** level
    k = aam.n_params
    modes = aam.appearance_modes
    m = aam.sampling.shape[0]
    root_m = np.sqrt(m)
    sigma = np.sqrt(np.maximum(aam.combined_variances, 1e-12))
    # Rows are scaled by 1/sqrt(m) so the data part is an RMS residual.
    prior = np.sqrt(prior_weight) * texture_noise / (sigma * root_m)
    centred_mean = aam.reference_shape - aam.reference_shape.mean(0)
    shape_basis = aam.shape_from_params.reshape(-1, 2, k) if k else np.zeros((aam.n_landmarks, 2, 0))
    # Sample positions are sampling @ landmarks, so their derivatives are
    # sampling @ (d landmarks / d p).
    sampling = aam.sampling * level_scale
    cache: dict = {}

    def evaluate(x):
        key = x.tobytes()
        if cache.get("key") == key:
            return cache["r"], cache["j"]
        c, pose = x[:k], x[k:]
        a, b = pose[0], pose[1]
        shape = centred_mean + (shape_basis @ c if k else 0.0)
        landmarks = _apply_pose(pose, shape)
        samples = sample_bilinear(stack, sampling @ landmarks).astype(np.float64)
        g, gx, gy = samples[:, 0], samples[:, 1], samples[:, 2]
        gn, _, std = _normalise_texture(g)
        err = gn - aam.appearance_mean
        resid = err - modes @ (modes.T @ err)
        # d landmarks / d p: (n_landmarks, 2, n_params)
        dl = np.empty((aam.n_landmarks, 2, k + 4))
        if k:
            dl[:, 0, :k] = a * shape_basis[:, 0] - b * shape_basis[:, 1]
            dl[:, 1, :k] = b * shape_basis[:, 0] + a * shape_basis[:, 1]
        dl[:, 0, k], dl[:, 1, k] = shape[:, 0], shape[:, 1]
        dl[:, 0, k + 1], dl[:, 1, k + 1] = -shape[:, 1], shape[:, 0]
        dl[:, 0, k + 2], dl[:, 1, k + 2] = 1.0, 0.0
        dl[:, 0, k + 3], dl[:, 1, k + 3] = 0.0, 1.0
        dx = sampling @ dl[:, 0]
        dy = sampling @ dl[:, 1]
        dg = gx[:, None] * dx + gy[:, None] * dy
        dgn = (dg - dg.mean(0) - gn[:, None] * (gn @ dg / m)) / std
        jac = dgn - modes @ (modes.T @ dgn)
        r = np.concatenate([resid / root_m, prior * c])
        j = np.zeros((m + k, k + 4))
        j[:m] = jac / root_m
        j[m:, :k] = np.diag(prior)
        cache.update(key=key, r=r, j=j, landmarks=landmarks, rms=float(np.sqrt(np.mean(resid ** 2))))
        return r, j

    x0 = np.concatenate([params0, pose0])
    solution = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1],
                             method=method, max_nfev=max_nfev, x_scale="jac",
                             xtol=1e-6, ftol=1e-6)
    evaluate(solution.x)
    params = solution.x[:k].copy()
    return FitResult(landmarks=cache["landmarks"].copy(), params=params,
                     pose=solution.x[k:].copy(), residual=cache["rms"],
                     n_iterations=int(solution.nfev), converged=bool(solution.status > 0),
                     params_sigma=float(np.max(np.abs(params) / sigma)) if k else 0.0)


def is_diverged(result: FitResult, image_shape: tuple[int, int], *,
                previous_residual: float | None = None, residual_jump: float = 2.0,
                residual_floor: float = 0.15, sigma_limit: float = 3.0,
                ) -> tuple[bool, str]:
    """Decide whether a fit has diverged.

    A fit is diverged when any of: its residual exceeds ``residual_jump``
    times the previous frame's (floored at ``residual_floor``, the residual
    expected from noise alone); a combined parameter lies beyond
    ``sigma_limit`` standard deviations; a landmark leaves the image; or the
    result is not finite.

    Returns
    -------
    diverged : bool
    reason : str
        Empty when not diverged.
    """
    rows, cols = image_shape[:2]
    points = result.landmarks
    if not (np.all(np.isfinite(points)) and np.isfinite(result.residual)):
        return True, "non-finite fit"
    if np.any(points[:, 0] < -0.5) or np.any(points[:, 0] > cols - 0.5) \
            or np.any(points[:, 1] < -0.5) or np.any(points[:, 1] > rows - 0.5):
        return True, "landmarks left the image"
    if result.params_sigma > sigma_limit:
        return True, f"parameters at {result.params_sigma:.1f} sigma (limit {sigma_limit})"
    reference = max(previous_residual if previous_residual is not None else 0.0, residual_floor)
    if result.residual > residual_jump * reference:
        return True, (f"residual {result.residual:.3f} jumped above {residual_jump} x "
                      f"{reference:.3f}")
    return False, ""
