"""The canonical head surface of a synthetic subject, and its 47 landmarks.

The face is parameterised on a 2D canonical parameter ``p = (a_mm, h_mm)``:
``a_mm`` is arc length around the vertical head axis (``a = R_REF * theta``
with ``theta`` the cylindrical angle, positive toward the subject's left,
i.e. +x) and ``h_mm`` is height (the y coordinate before deformation). A
surface point is::

    x = r(a, h) sin(theta),  y = h,  z = r(a, h) cos(theta)

where ``r`` is a flattened elliptical head section plus radial feature
bumps (nose, brow ridge, eye sockets and eyeballs, cheekbones, lips, chin).
Because the features are radial the map from ``p`` to the cylinder angle is
monotone, so cylindrical UV maps of the neutral face never fold.

Everything is in millimetres. Per-subject variation (feature positions,
sizes, skin and hair colour) comes from :func:`make_subject`.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

#: Reference radius turning the cylinder angle into arc length (mm/rad).
R_REF_MM = 80.0
#: The scanned domain in canonical parameters: a superellipse in (a, h).
DOMAIN_HALF_WIDTH_MM = 130.0
DOMAIN_CENTRE_H_MM = -10.0
DOMAIN_HALF_HEIGHT_MM = 112.0
_DOMAIN_POWER = 4.0

LANDMARK_NAMES: tuple[str, ...] = (
    # brows, inner to outer (10)
    "right_brow_inner", "right_brow_inner_mid", "right_brow_mid",
    "right_brow_outer_mid", "right_brow_outer",
    "left_brow_inner", "left_brow_inner_mid", "left_brow_mid",
    "left_brow_outer_mid", "left_brow_outer",
    # eyes (12)
    "right_eye_outer_corner", "right_eye_upper_outer", "right_eye_upper_inner",
    "right_eye_inner_corner", "right_eye_lower_inner", "right_eye_lower_outer",
    "left_eye_inner_corner", "left_eye_upper_inner", "left_eye_upper_outer",
    "left_eye_outer_corner", "left_eye_lower_outer", "left_eye_lower_inner",
    # nose (9)
    "nose_bridge_top", "nose_bridge_mid", "nose_bridge_low", "nose_tip",
    "right_ala", "right_nostril", "subnasale", "left_nostril", "left_ala",
    # outer lips (10)
    "mouth_corner_right", "upper_lip_right_outer", "upper_lip_right_peak",
    "upper_lip_centre", "upper_lip_left_peak", "upper_lip_left_outer",
    "mouth_corner_left", "lower_lip_left", "lower_lip_centre", "lower_lip_right",
    # inner lips (6)
    "inner_upper_lip_right", "inner_upper_lip_centre", "inner_upper_lip_left",
    "inner_lower_lip_left", "inner_lower_lip_centre", "inner_lower_lip_right",
)
assert len(LANDMARK_NAMES) == 47

FEMALE = {"Eva", "Gwenda", "Helen", "Kornelia", "Michaela", "Nat"}


@dataclass(frozen=True)
class FaceShape:
    """One subject's face: feature positions and sizes (mm) and colours.

    ``eye_a`` etc. are the left-side (positive ``a``) positions; the right
    side mirrors them.
    """

    name: str
    head_half_width: float = 76.0
    head_depth: float = 92.0
    eye_a: float = 32.0
    eye_h: float = 36.0
    eye_half_width: float = 13.0
    eye_upper: float = 4.6       # aperture half-height above the eye line
    eye_lower: float = 3.4       # and below it
    brow_h: float = 52.0
    nose_tip_h: float = -12.0
    nose_base_h: float = -24.0
    nose_protrusion: float = 22.0
    ala_a: float = 14.0
    mouth_h: float = -48.0
    mouth_half_width: float = 24.0
    upper_lip: float = 7.0       # vermilion height at the centre
    lower_lip: float = 9.0
    chin_h: float = -84.0
    chin_size: float = 7.0
    cheek_fullness: float = 3.0
    hairline_h: float = 90.0
    skin_rgb: tuple[float, float, float] = (0.80, 0.58, 0.47)
    lip_rgb: tuple[float, float, float] = (0.66, 0.30, 0.32)
    hair_rgb: tuple[float, float, float] = (0.22, 0.15, 0.10)
    iris_rgb: tuple[float, float, float] = (0.30, 0.40, 0.55)
    freckle_density: float = 0.3
    stubble: float = 0.0
    cylinder_offset_mm: tuple[float, float] = field(default=(0.0, 0.0))  # (x, z)


def _name_key(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def make_subject(name: str, seed: int = 0) -> FaceShape:
    """A seeded per-subject face.

    Parameters
    ----------
    name : str
        Subject name (also seeds the variation).
    seed : int
        Corpus seed.

    Returns
    -------
    FaceShape
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, _name_key(name), 11]))
    sw = rng.uniform(0.95, 1.05)   # width scale
    sh = rng.uniform(0.95, 1.05)   # height scale
    female = name in FEMALE
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    tone = u(0.85, 1.05)
    skin = np.array([0.80, 0.58, 0.47]) * tone + np.array([0.0, u(-0.03, 0.03), u(-0.03, 0.03)])
    hair = [(0.22, 0.15, 0.10), (0.12, 0.09, 0.07), (0.45, 0.32, 0.18),
            (0.35, 0.20, 0.10)][int(rng.integers(4))]
    iris = [(0.30, 0.40, 0.55), (0.35, 0.25, 0.15), (0.32, 0.42, 0.30),
            (0.45, 0.48, 0.50)][int(rng.integers(4))]
    return FaceShape(
        name=name,
        head_half_width=76.0 * sw * (0.96 if female else 1.02),
        head_depth=92.0 * u(0.97, 1.03),
        eye_a=32.0 * sw + u(-1.5, 1.5),
        eye_h=36.0 * sh,
        eye_half_width=13.0 * u(0.93, 1.07),
        eye_upper=4.6 * u(0.85, 1.15),
        eye_lower=3.4 * u(0.85, 1.15),
        brow_h=36.0 * sh + u(14.0, 18.0),
        nose_tip_h=-12.0 * sh + u(-2, 2),
        nose_base_h=-24.0 * sh + u(-1.5, 1.5),
        nose_protrusion=u(18.0, 25.0),
        ala_a=14.0 * u(0.9, 1.12),
        mouth_h=-48.0 * sh + u(-2, 2),
        mouth_half_width=24.0 * sw * u(0.92, 1.08),
        upper_lip=u(5.5, 8.0),
        lower_lip=u(7.5, 10.5),
        chin_h=-84.0 * sh + u(-3, 3),
        chin_size=u(5.0, 8.5),
        cheek_fullness=u(1.5, 4.5),
        hairline_h=90.0 * sh + u(-6, 6),
        skin_rgb=tuple(float(c) for c in np.clip(skin, 0, 1)),
        lip_rgb=(u(0.62, 0.72), u(0.22, 0.28), u(0.25, 0.32)),
        hair_rgb=hair,
        iris_rgb=iris,
        freckle_density=u(0.05, 1.0),
        stubble=0.0 if female else u(0.2, 0.8),
        cylinder_offset_mm=(u(-2, 2), u(-3, 3)),
    )


# -- small smooth building blocks -------------------------------------------

def gauss(a, h, ca, ch, sa, sh):
    """Anisotropic Gaussian bump in canonical parameters."""
    return np.exp(-0.5 * (((a - ca) / sa) ** 2 + ((h - ch) / sh) ** 2))


def gauss2(a, h, ca, ch, sa, sh):
    """A Gaussian bump and its mirror image across the midline."""
    return gauss(a, h, ca, ch, sa, sh) + gauss(a, h, -ca, ch, sa, sh)


def softplus(x, width):
    """Smooth ``max(x, 0)`` with a transition ``width`` wide."""
    z = np.asarray(x) / width
    return width * np.logaddexp(0.0, z)


def sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x)))


def smoothstep(edge0, edge1, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def in_domain(params: np.ndarray) -> np.ndarray:
    """Whether canonical points lie inside the scanned face domain."""
    a = params[..., 0] / DOMAIN_HALF_WIDTH_MM
    h = (params[..., 1] - DOMAIN_CENTRE_H_MM) / DOMAIN_HALF_HEIGHT_MM
    return np.abs(a) ** _DOMAIN_POWER + np.abs(h) ** _DOMAIN_POWER <= 1.0


def domain_boundary(n_points: int, scale: float = 1.0) -> np.ndarray:
    """``n_points`` points around the domain boundary (counter-clockwise)."""
    t = np.linspace(0.0, 2 * np.pi, n_points, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    k = 2.0 / _DOMAIN_POWER
    a = scale * DOMAIN_HALF_WIDTH_MM * np.sign(c) * np.abs(c) ** k
    h = DOMAIN_CENTRE_H_MM + scale * DOMAIN_HALF_HEIGHT_MM * np.sign(s) * np.abs(s) ** k
    return np.stack([a, h], axis=1)


def eye_aperture(shape: FaceShape, a, h):
    """Signed eye-opening test in canonical parameters.

    Returns
    -------
    inside : array
        Positive inside either eye's almond-shaped aperture (in mm of
        vertical margin), negative outside.
    side_a : array
        The centre ``a`` of the nearer eye (``+eye_a`` or ``-eye_a``).
    """
    side_a = np.where(a >= 0, shape.eye_a, -shape.eye_a)
    da = (a - side_a) / shape.eye_half_width
    lens = 1.0 - da ** 2
    dh = h - shape.eye_h
    half = np.where(dh >= 0, shape.eye_upper, shape.eye_lower) * lens
    return half - np.abs(dh), side_a


def lip_profile(shape: FaceShape, a):
    """Vermilion heights above and below the mouth line at arc ``a`` (mm)."""
    t = np.clip(1.0 - (a / shape.mouth_half_width) ** 2, 0.0, 1.0)
    bow = 1.0 - 0.18 * np.exp(-0.5 * (a / 3.0) ** 2) + 0.06 * gauss2(a, 0, 6.0, 0, 2.5, 1)
    upper = shape.upper_lip * np.sqrt(t) * bow
    lower = shape.lower_lip * t ** 0.6
    return upper, lower


# -- the neutral surface ---------------------------------------------------

def _nose_profile(shape: FaceShape, h):
    knots_h = [shape.nose_base_h - 7.0, shape.nose_base_h, shape.nose_tip_h,
               0.5 * (shape.nose_tip_h + shape.eye_h), shape.eye_h + 2.0, shape.eye_h + 14.0]
    prot = np.array([0.0, 0.35, 1.0, 0.55, 0.22, 0.0]) * shape.nose_protrusion
    width = [6.0, 9.5, 8.0, 6.0, 6.5, 9.0]
    from scipy.interpolate import PchipInterpolator
    return (PchipInterpolator(knots_h, prot, extrapolate=False)(h),
            PchipInterpolator(knots_h, width, extrapolate=False)(h))


def radial_offset(shape: FaceShape, params: np.ndarray) -> np.ndarray:
    """Feature relief added to the head section, in mm (outward positive)."""
    a, h = params[..., 0], params[..., 1]
    s = shape
    prot, width = _nose_profile(s, h)
    prot = np.nan_to_num(prot)
    width = np.nan_to_num(width, nan=6.0)
    r = prot * np.exp(-0.5 * (a / width) ** 2)
    r += 5.0 * gauss2(a, h, s.ala_a, s.nose_base_h + 3.0, 4.5, 4.5)
    r -= 2.5 * gauss2(a, h, 6.0, s.nose_base_h + 0.5, 2.8, 1.8)
    r -= 10.0 * gauss2(a, h, s.eye_a, s.eye_h + 2.0, 15.0, 12.0)          # sockets
    r += 6.0 * gauss2(a, h, s.eye_a, s.eye_h, 10.0, 6.5)                  # eyeballs
    r += 4.0 * gauss2(a, h, s.eye_a, s.brow_h, 20.0, 6.0)                 # brow ridge
    r += 2.0 * gauss(a, h, 0.0, s.brow_h - 3.0, 8.0, 8.0)                 # glabella
    r += 5.0 * gauss2(a, h, s.eye_a + 14.0, s.eye_h - 25.0, 16.0, 14.0)   # cheekbones
    r += s.cheek_fullness * gauss2(a, h, 42.0, s.mouth_h + 12.0, 18.0, 16.0)
    r += 3.0 * gauss(a, h, 0.0, s.mouth_h + 14.0, 24.0, 10.0)             # maxilla
    r += 4.5 * gauss(a, h, 0.0, s.mouth_h + 0.45 * s.upper_lip, 0.75 * s.mouth_half_width, 3.5)
    r += 4.0 * gauss(a, h, 0.0, s.mouth_h - 0.45 * s.lower_lip, 0.7 * s.mouth_half_width, 4.0)
    lens = np.clip(1.0 - (a / s.mouth_half_width) ** 2, 0.0, 1.0)
    r -= 1.5 * lens * np.exp(-0.5 * ((h - s.mouth_h) / 0.9) ** 2)      # mouth line
    r -= 0.8 * gauss(a, h, 0.0, 0.5 * (s.nose_base_h + s.mouth_h) + 2, 2.5, 5.0)  # philtrum
    r -= 3.0 * gauss(a, h, 0.0, s.mouth_h - s.lower_lip - 6.0, 16.0, 4.5)  # labiomental
    r += s.chin_size * gauss(a, h, 0.0, s.chin_h, 17.0, 11.0)
    return r


def head_section(shape: FaceShape, theta, h):
    """Radius of the bare head (no features) at angle ``theta``, height ``h``."""
    width = shape.head_half_width * (1.0 - 0.22 * smoothstep(-30.0, -125.0, h)
                                     - 0.06 * smoothstep(60.0, 115.0, h))
    depth = (shape.head_depth - 6.0 * smoothstep(-50.0, -125.0, h)
             - 0.0018 * np.maximum(h - 45.0, 0.0) ** 2)
    n = 2.5
    return (np.abs(np.sin(theta) / width) ** n + np.abs(np.cos(theta) / depth) ** n) ** (-1.0 / n)


def radial_direction(params: np.ndarray) -> np.ndarray:
    """Unit outward direction (sin theta, 0, cos theta) at each parameter."""
    theta = params[..., 0] / R_REF_MM
    return np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=-1)


def neutral_surface(shape: FaceShape, params: np.ndarray) -> np.ndarray:
    """Neutral, unposed face-surface points.

    Parameters
    ----------
    shape : FaceShape
    params : (..., 2) float array
        Canonical ``(a_mm, h_mm)``.

    Returns
    -------
    (..., 3) float64 array, mm, in the head frame (x left, y up, z out).
    """
    params = np.asarray(params, dtype=np.float64)
    theta = params[..., 0] / R_REF_MM
    h = params[..., 1]
    r = head_section(shape, theta, h) + radial_offset(shape, params)
    return np.stack([r * np.sin(theta), h, r * np.cos(theta)], axis=-1)


# -- landmarks -------------------------------------------------------------

def landmark_params(shape: FaceShape) -> np.ndarray:
    """Canonical parameters of the 47 landmarks, ordered as LANDMARK_NAMES.

    Returns
    -------
    (47, 2) float64 array of ``(a_mm, h_mm)``. "Right" is the subject's
    right (negative ``a``).
    """
    s = shape
    pts: list[tuple[float, float]] = []
    # brows: inner -> outer, arched
    brow_a = np.linspace(s.eye_a - 17.0, s.eye_a + 17.0, 5)
    arch = 3.0 * (1.0 - ((np.arange(5) - 2.6) / 2.6) ** 2)
    for sign in (-1.0, 1.0):
        for ba, ar in zip(brow_a, arch):
            pts.append((sign * ba, s.brow_h + ar))
    # eyes: the lens boundary at 40% of the half-width from the centre
    hw, k = s.eye_half_width, 0.4
    up = s.eye_h + s.eye_upper * (1 - k ** 2)
    lo = s.eye_h - s.eye_lower * (1 - k ** 2)
    ex = s.eye_a
    pts += [(-(ex + hw), s.eye_h), (-(ex + k * hw), up), (-(ex - k * hw), up),
            (-(ex - hw), s.eye_h), (-(ex - k * hw), lo), (-(ex + k * hw), lo)]
    pts += [(ex - hw, s.eye_h), (ex - k * hw, up), (ex + k * hw, up),
            (ex + hw, s.eye_h), (ex + k * hw, lo), (ex - k * hw, lo)]
    # nose
    pts += [(0.0, s.eye_h + 2.0), (0.0, 0.5 * (s.eye_h + s.nose_tip_h) + 4.0),
            (0.0, s.nose_tip_h + 8.0), (0.0, s.nose_tip_h),
            (-(s.ala_a + 2.0), s.nose_base_h + 3.0), (-6.0, s.nose_base_h + 0.5),
            (0.0, s.nose_base_h - 1.5),
            (6.0, s.nose_base_h + 0.5), (s.ala_a + 2.0, s.nose_base_h + 3.0)]
    # outer lips: a little inside the vermilion border, so they sit on lip
    mw, m = s.mouth_half_width, s.mouth_h
    outer_a = np.array([0.62 * mw, 0.25 * mw, 0.0, -0.25 * mw, -0.62 * mw])
    upper, _ = lip_profile(s, outer_a)
    corner = 0.97 * mw
    pts.append((-corner, m))
    for oa, up_h in zip(outer_a[::-1], upper[::-1]):   # right outer -> left outer
        pts.append((float(oa), m + 0.8 * float(up_h)))
    pts.append((corner, m))
    low_a = np.array([0.5 * mw, 0.0, -0.5 * mw])
    _, lower = lip_profile(s, low_a)
    for la, lo_h in zip(low_a, lower):
        pts.append((float(la), m - 0.8 * float(lo_h)))
    # inner lips: just outside the dark mouth line
    inner_a = np.array([-0.45 * mw, 0.0, 0.45 * mw])
    for ia in inner_a:
        pts.append((float(ia), m + 1.6))
    for ia in inner_a[::-1]:
        pts.append((float(ia), m - 1.6))
    return np.asarray(pts, dtype=np.float64)
