"""The UV texture samples of eq. 3's texture model (``I``): registered UV
textures reduced to the model's size, the face region they cover, and the
model's texture as an image."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import ParameterError

if TYPE_CHECKING:
    from .morphable import MorphableModel

__all__ = ["texture_size", "uv_texture_samples", "uv_texture_missing", "texture_region",
           "model_texture_image", "fill_outside_region"]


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


def uv_texture_missing(masks: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Pixels of the model's face that a frame's scan does not cover.

    The pixels :func:`uv_texture_samples` fills from the nearest covered
    one: the texture PCA treats them as missing data
    (:func:`d3dfacs.geometry.missing_pca.em_pca`) rather than as colours.

    Parameters
    ----------
    masks : (frames, rows_m, cols_m) bool, the registered textures' coverage
    region : (rows_t, cols_t) bool, at the model's size

    Returns
    -------
    (frames, rows_t, cols_t) bool
    """
    import cv2

    out = np.zeros((len(masks),) + tuple(region.shape), bool)
    for i, mask in enumerate(masks):
        weight = cv2.resize(np.asarray(mask, np.float32), region.shape[::-1],
                            interpolation=cv2.INTER_AREA)
        out[i] = region & ~(weight > 1e-3)  # the same coverage test as uv_texture_samples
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


def fill_outside_region(image: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """A UV image whose pixels outside the face take the nearest face pixel.

    The texture model is 0 (black) outside its face region; a mesh triangle
    whose UVs reach past the region's edge (bilinear lookups, the outer
    ring of vertices) would show black on the exported face. Filling them
    from the nearest face pixel keeps the face free of black pixels.

    Parameters
    ----------
    image : (rows, cols, 3) array
    region : (rows, cols) bool, optional
        The face; default: pixels that are not exactly 0 in every channel.

    Returns
    -------
    (rows, cols, 3) array of ``image``'s dtype
    """
    from scipy import ndimage

    image = np.asarray(image)
    region = np.any(image != 0, axis=2) if region is None else np.asarray(region, bool)
    if region.all() or not region.any():
        return image.copy()
    rows, cols = ndimage.distance_transform_edt(~region, return_distances=False,
                                                return_indices=True)
    return image[rows, cols]
