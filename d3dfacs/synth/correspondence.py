"""Ground-truth correspondence between synthetic identities (for Step 3).

Every synthetic subject's face is the same construction (:mod:`.face`) with
its own feature positions and sizes, so "the same anatomical point" on two
subjects is well defined: the point at the same place relative to the
features. The **anatomical parametrisation** maps a subject's canonical
parameters ``p = (a_mm, h_mm)`` to shared coordinates ``q = (alpha, beta)``,
those of the reference face :data:`REFERENCE` (``FaceShape`` defaults):

- height: ``beta`` is piecewise linear in ``h`` through the feature heights
  chin, mouth, nose base, nose tip, eye line, brow, hairline (each subject's
  mapped onto the reference's), slope 1 beyond the chin and hairline;
- width: ``alpha = sign(a) g(|a|, beta)``, with ``g`` piecewise linear in
  ``|a|`` through the features of three bands -- eye (inner and outer eye
  corner), nose (ala), mouth (mouth corner) -- each band's knots mapped
  onto the reference's, the edge of the scanned domain fixed; between band
  heights the three maps are blended linearly in ``beta`` (constant beyond
  the outer bands). A positive blend of increasing maps is increasing, so
  the map is one-to-one.

So eye corners, mouth corners, the nose and the feature heights of every
subject land exactly on the reference's; in between, the correspondence is
the linear interpolation a plastic surgeon's proportional grid would give.
This is a modelling choice, stated rather than measured: it is the
correspondence Step 3 is scored against across subjects. Outside the
landmark hull (forehead, temples, jaw line, ears) nothing pins it but the
grid: there it is a convention, not anatomy, and cross-subject Step 3
errors there measure agreement with the convention
(``schemas/registration.md``, "Step 3 against ground truth").

:func:`anatomical_mm` puts ``q`` on the reference face's neutral surface
(mm): two subjects' points correspond when their ``anatomical_mm`` agree,
and the distance between two ``anatomical_mm`` is a distance on one face.
"""
from __future__ import annotations

import numpy as np

from .face import DOMAIN_HALF_WIDTH_MM, FaceShape, neutral_surface

#: The reference identity of the anatomical coordinates.
REFERENCE = FaceShape(name="reference")


def _height_knots(s: FaceShape) -> np.ndarray:
    return np.array([s.chin_h, s.mouth_h, s.nose_base_h, s.nose_tip_h, s.eye_h, s.brow_h,
                     s.hairline_h], np.float64)


def _band_knots(s: FaceShape) -> dict[str, np.ndarray]:
    """``|a|`` knots of the width map per band (0 and the domain edge fixed)."""
    return {"mouth": np.array([0.0, s.mouth_half_width, DOMAIN_HALF_WIDTH_MM]),
            "nose": np.array([0.0, s.ala_a, DOMAIN_HALF_WIDTH_MM]),
            "eye": np.array([0.0, s.eye_a - s.eye_half_width, s.eye_a + s.eye_half_width,
                             DOMAIN_HALF_WIDTH_MM])}


def _piecewise(x: np.ndarray, knots: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Piecewise linear through (knots, targets), slope 1 beyond the ends."""
    y = np.interp(x, knots, targets)
    y = np.where(x < knots[0], targets[0] + (x - knots[0]), y)
    return np.where(x > knots[-1], targets[-1] + (x - knots[-1]), y)


def _band_weights(beta: np.ndarray) -> dict[str, np.ndarray]:
    """Blend of the three width bands at reference height ``beta``."""
    r = REFERENCE
    centres = np.array([r.mouth_h, r.nose_base_h, r.eye_h])
    out = {}
    for k, name in enumerate(("mouth", "nose", "eye")):
        one_hot = np.zeros(3)
        one_hot[k] = 1.0
        out[name] = np.interp(beta, centres, one_hot)
    return out


def anatomical_params(shape: FaceShape, params: np.ndarray) -> np.ndarray:
    """A subject's canonical ``(a_mm, h_mm)`` -> shared ``(alpha, beta)`` (mm of REFERENCE).

    Parameters
    ----------
    shape : FaceShape
    params : (..., 2) float array

    Returns
    -------
    (..., 2) float64
    """
    params = np.asarray(params, np.float64)
    a, h = params[..., 0], params[..., 1]
    beta = _piecewise(h, _height_knots(shape), _height_knots(REFERENCE))
    weights = _band_weights(beta)
    mine, ref = _band_knots(shape), _band_knots(REFERENCE)
    width = sum(weights[b] * _piecewise(np.abs(a), mine[b], ref[b]) for b in weights)
    return np.stack([np.sign(a) * width, beta], axis=-1)


def anatomical_mm(shape: FaceShape, params: np.ndarray) -> np.ndarray:
    """The reference face's neutral surface point (mm) anatomically matching ``params``.

    Returns
    -------
    (..., 3) float64, mm
    """
    return neutral_surface(REFERENCE, anatomical_params(shape, params))
