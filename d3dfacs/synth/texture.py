"""Skin albedo fixed to the canonical surface, and per-frame UV-map rendering.

The albedo is an image over the canonical parameter plane ``(a_mm, h_mm)``
(so it moves with the skin): skin tone with low-frequency mottling and
blush, pores, freckles and moles, stubble, lips with vertical lines, the
dark mouth line (stretched into the mouth opening when the lips part, with
a band of teeth), sclera with lash lines and lid creases, brows drawn as
hair strokes, nostrils and the hairline. Expression wrinkles (forehead
lines, glabellar furrows, nose wrinkles, crow's feet, nasolabial fold,
chin dimpling, lip lines) are separate darkening maps weighted by the
active AUs. Irises are drawn per frame, inside the sclera only, so eye
turns (61-64) move them and the lids cover them.

A frame is rendered by rasterising its mesh in UV space, interpolating the
canonical parameter and the vertex normal at each pixel, sampling the
albedo with ``cv2.remap``, and applying drifting Lambertian shading,
exposure and sensor noise, so brightness constancy does not hold exactly.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Mapping

import cv2
import numpy as np

from ..geometry.raster import rasterise_interpolate, uv_to_px
from .actions import MOUTH_OPENING  # how far each code parts the lips (teeth show in proportion)
from .face import (FaceShape, _name_key, eye_aperture, gauss, gauss2, lip_profile,
                   sigmoid)

#: Extent of the albedo image in canonical parameters (mm).
ALBEDO_A_RANGE_MM = (-136.0, 136.0)
ALBEDO_H_RANGE_MM = (-132.0, 110.0)
IRIS_RADIUS_MM = 5.6
#: Blinn-Phong exponent of the skin's specular lobe: assumed, a broad lobe
#: (skin's specular reflection is rough; Weyrich et al. 2006 fitted an analytic
#: BRDF to 149 faces, their roughness values not verified here).
SHININESS = 25.0
PUPIL_RADIUS_MM = 2.1

# Which wrinkle maps each code deepens, and how strongly (darkening at E).
WRINKLES: dict[int, tuple[tuple[str, float], ...]] = {
    1: (("forehead_centre", 0.35),), 2: (("forehead_lateral", 0.35),),
    4: (("glabella", 0.45),), 9: (("nose", 0.45), ("glabella", 0.15)),
    6: (("crows_feet", 0.4),), 7: (("crows_feet", 0.15),),
    10: (("nasolabial", 0.3),), 11: (("nasolabial", 0.45),), 12: (("nasolabial", 0.35),),
    13: (("nasolabial", 0.3),), 14: (("nasolabial", 0.15),), 17: (("chin", 0.4),),
    18: (("lip_lines", 0.5),), 22: (("lip_lines", 0.4),), 23: (("lip_lines", 0.35),),
    24: (("lip_lines", 0.35), ("chin", 0.15)), 28: (("lip_lines", 0.3),),
}
# The 1+4 interaction has its own look: short central forehead lines.
INTERACTION_WRINKLES = {(1, 4): (("forehead_grief", 0.5),)}


@dataclass(frozen=True)
class Albedo:
    """A subject's albedo over the canonical parameter plane.

    Attributes
    ----------
    rgb : (rows, cols, 3) float32 in [0, 1]
        Row 0 is the top (``h = ALBEDO_H_RANGE_MM[1]``).
    wrinkles : dict name -> (rows, cols) float32 in [0, 1]
    mm_per_px : float
    """

    rgb: np.ndarray
    wrinkles: dict
    mm_per_px: float

    def param_to_px(self, a_mm, h_mm):
        """Albedo-image pixel ``(x, y)`` of canonical parameters."""
        return ((a_mm - ALBEDO_A_RANGE_MM[0]) / self.mm_per_px - 0.5,
                (ALBEDO_H_RANGE_MM[1] - h_mm) / self.mm_per_px - 0.5)


def _blurred_noise(rng, shape, sigma_px, anisotropy=(1.0, 1.0)):
    noise = rng.standard_normal(shape).astype(np.float32)
    sx, sy = sigma_px * anisotropy[0], sigma_px * anisotropy[1]
    if max(sx, sy) > 0.3:
        noise = cv2.GaussianBlur(noise, (0, 0), sigmaX=max(sx, 0.3), sigmaY=max(sy, 0.3))
    std = float(noise.std())
    return noise / std if std > 0 else noise


def _blobs(rng, grid_shape, centres_px, sigma_px, strength):
    impulses = np.zeros(grid_shape, np.float32)
    cols = np.clip(np.round(centres_px[:, 0]).astype(int), 0, grid_shape[1] - 1)
    rows = np.clip(np.round(centres_px[:, 1]).astype(int), 0, grid_shape[0] - 1)
    np.add.at(impulses, (rows, cols), strength.astype(np.float32))
    sigma = max(sigma_px, 0.5)
    blurred = cv2.GaussianBlur(impulses, (0, 0), sigma)
    return blurred * (2 * np.pi * sigma ** 2)   # peak ~ strength


def _mix(rgb, mask, colour):
    mask = mask[..., None]
    return rgb * (1 - mask) + np.asarray(colour, np.float32) * mask


def _brow_curve(s: FaceShape, a):
    aa = np.abs(a)
    t = (aa - (s.eye_a - 17.0)) / 34.0
    centre = s.brow_h + 3.0 * (1.0 - ((t * 4 - 2.6) / 2.6) ** 2)
    thickness = 6.5 - 3.5 * np.clip(t, 0, 1)
    ends = sigmoid((t + 0.05) / 0.04) * sigmoid((1.08 - t) / 0.04)
    return centre, thickness, ends


@functools.lru_cache(maxsize=6)
def make_albedo(shape: FaceShape, mm_per_px: float, seed: int = 0) -> Albedo:
    """Build a subject's albedo and wrinkle maps (cached per process).

    Parameters
    ----------
    shape : FaceShape
    mm_per_px : float
        Sampling of the albedo image in canonical mm.
    seed : int

    Returns
    -------
    Albedo
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, _name_key(shape.name), 23]))
    res = float(mm_per_px)
    cols = int(np.ceil((ALBEDO_A_RANGE_MM[1] - ALBEDO_A_RANGE_MM[0]) / res))
    rows = int(np.ceil((ALBEDO_H_RANGE_MM[1] - ALBEDO_H_RANGE_MM[0]) / res))
    a = (ALBEDO_A_RANGE_MM[0] + (np.arange(cols, dtype=np.float32) + 0.5) * res)[None, :]
    h = (ALBEDO_H_RANGE_MM[1] - (np.arange(rows, dtype=np.float32) + 0.5) * res)[:, None]
    a, h = np.broadcast_arrays(a, h)
    grid = (rows, cols)
    s = shape
    px = lambda mm: mm / res  # noqa: E731

    # skin: tone, mottling, blush, pores
    rgb = np.empty(grid + (3,), np.float32)
    rgb[:] = np.asarray(s.skin_rgb, np.float32)
    mottle = _blurred_noise(rng, grid, px(6.0))
    rgb *= (1.0 + 0.05 * mottle)[..., None]
    red = _blurred_noise(rng, grid, px(10.0))
    blush = gauss2(a, h, 40.0, s.mouth_h + 22.0, 18.0, 14.0) + 0.6 * gauss(a, h, 0, s.nose_tip_h, 8, 8)
    rgb[..., 0] += 0.025 * red + 0.06 * blush
    rgb[..., 1] -= 0.02 * blush
    pores = _blurred_noise(rng, grid, px(0.25))
    rgb *= (1.0 + 0.05 * pores)[..., None]
    n_pits = int(4.0 * rows * cols * res * res * 0.02)
    pits = _blobs(rng, grid, rng.uniform([0, 0], [cols, rows], size=(n_pits, 2)),
                  px(0.18), rng.uniform(0.3, 1.0, n_pits))
    rgb *= (1.0 - 0.12 * np.clip(pits, 0, 1))[..., None]

    # freckles (around nose and cheeks) and a few moles
    n_freckles = int(400 * s.freckle_density)
    centres = np.stack([rng.normal(0.0, 35.0, n_freckles),
                        rng.normal(s.nose_tip_h + 5.0, 18.0, n_freckles)], axis=1)
    fx, fy = Albedo(rgb, {}, res).param_to_px(centres[:, 0], centres[:, 1])
    freckles = _blobs(rng, grid, np.stack([fx, fy], 1), px(0.6), rng.uniform(0.2, 0.6, n_freckles))
    moles_mm = rng.uniform([-90, -90], [90, 70], size=(3, 2))
    mx, my = Albedo(rgb, {}, res).param_to_px(moles_mm[:, 0], moles_mm[:, 1])
    moles = _blobs(rng, grid, np.stack([mx, my], 1), px(1.0), np.full(3, 0.9))
    spots = np.clip(freckles + moles, 0.0, 0.8)[..., None]
    rgb *= 1.0 - spots * np.array([0.35, 0.45, 0.5], np.float32)

    # stubble on the lower face
    if s.stubble > 0:
        beard = sigmoid((s.nose_base_h - 6.0 - h) / 4.0) * np.exp(-0.5 * (a / 70.0) ** 4)
        dots = np.clip(_blurred_noise(rng, grid, px(0.2)), 0, None)
        rgb *= (1.0 - s.stubble * 0.12 * beard * (0.5 + 0.3 * dots))[..., None]

    # lips: vermilion with vertical lines, then the mouth line with teeth
    upper, lower = lip_profile(s, a)
    dh = h - s.mouth_h
    d_up = np.minimum(dh, upper - dh)
    d_lo = np.minimum(-dh, lower + dh)
    lip = np.where(dh >= 0, sigmoid(d_up / 0.3), sigmoid(d_lo / 0.3))
    lip = lip * (upper + lower > 0.5)
    lines = 1.0 - 0.08 * np.abs(np.sin(a * (np.pi / 1.3))) ** 4
    lip_rgb = np.asarray(s.lip_rgb, np.float32) * lines[..., None] * (
        1.0 + 0.05 * _blurred_noise(rng, grid, px(1.0)))[..., None]
    rgb = rgb * (1 - lip[..., None]) + lip_rgb * lip[..., None]
    lens = np.clip(1.0 - (a / s.mouth_half_width) ** 2, 0.0, 1.0)
    gap = 1.0 * np.sqrt(lens)
    strip = sigmoid((gap - np.abs(dh)) / 0.12) * (lens > 0)
    # teeth show only when the lips part (see render_texture)
    teeth = sigmoid((dh - 0.15) / 0.08) * sigmoid((0.75 - dh) / 0.08) * sigmoid(
        (0.55 * s.mouth_half_width - np.abs(a)) / 1.0)
    rgb = _mix(rgb, strip.astype(np.float32), (0.16, 0.05, 0.05))

    # eyes: sclera, lash lines, lid creases, under-eye shadow
    inside, side_a = eye_aperture(s, a, h)
    sclera = sigmoid(inside / 0.25)
    corner = np.exp(-0.5 * (((np.abs(a) - (s.eye_a - s.eye_half_width + 2.0)) / 2.0) ** 2))
    sclera_rgb = np.stack([0.86 + 0.0 * a, 0.82 - 0.12 * corner, 0.80 - 0.12 * corner], -1)
    rgb = rgb * (1 - sclera[..., None]) + sclera_rgb.astype(np.float32) * sclera[..., None]
    above = h > s.eye_h
    lash = np.exp(-0.5 * (inside / np.where(above, 0.45, 0.25)) ** 2) * (inside < 0.3)
    lash = lash * np.where(above, 0.9, 0.45) * np.exp(-0.5 * ((a - side_a) / (1.2 * s.eye_half_width)) ** 8)
    rgb = _mix(rgb, lash.astype(np.float32), (0.08, 0.06, 0.05))
    crease_h = s.eye_h + s.eye_upper * np.clip(1 - ((a - side_a) / s.eye_half_width) ** 2, 0, 1) + 4.0
    crease = np.exp(-0.5 * ((h - crease_h) / 0.8) ** 2) * np.exp(-0.5 * ((a - side_a) / 12.0) ** 4)
    under = gauss2(a, h, s.eye_a, s.eye_h - s.eye_lower - 5.0, 11.0, 3.5)
    rgb *= (1.0 - 0.18 * crease - 0.10 * under)[..., None]

    # brows: hair strokes along the brow curve
    centre, thickness, ends = _brow_curve(s, a)
    brow = sigmoid((0.5 * thickness - np.abs(h - centre)) / 0.6) * ends
    strokes = _blurred_noise(rng, grid, px(0.3), anisotropy=(6.0, 1.0))
    density = np.clip(brow * (0.75 + 0.3 * strokes), 0, 1).astype(np.float32)
    rgb = _mix(rgb, 0.95 * density, np.asarray(s.hair_rgb, np.float32) * 0.6)

    # nostrils
    nostril = np.zeros(grid, np.float32)
    for sign in (-1, 1):
        r = np.sqrt(((a - sign * 6.0) / 3.2) ** 2 + ((h - s.nose_base_h - 0.5) / 1.8) ** 2)
        nostril = np.maximum(nostril, sigmoid((1.0 - r) / 0.15))
    rgb = _mix(rgb, nostril, (0.14, 0.07, 0.06))

    # hair: above the hairline and beside the temples
    wobble = 3.0 * _blurred_noise(rng, (1, cols), px(8.0))
    hairline = s.hairline_h - 12.0 * (np.abs(a) / 60.0) ** 2 + wobble
    hair = sigmoid((h - hairline) / 1.2)
    hair = np.maximum(hair, sigmoid((np.abs(a) - 112.0) / 2.0) * sigmoid((h - s.eye_h + 5.0) / 3.0))
    strands = _blurred_noise(rng, grid, px(0.3), anisotropy=(1.0, 8.0))
    hair_rgb = np.asarray(s.hair_rgb, np.float32) * (1.0 + 0.25 * strands)[..., None]
    rgb = rgb * (1 - hair[..., None]) + hair_rgb * hair[..., None]

    wrinkles = _wrinkle_maps(rng, s, a, h, grid, res)
    wrinkles["teeth"] = np.clip(teeth * strip, 0, 1).astype(np.float32)
    return Albedo(np.clip(rgb, 0.0, 1.0).astype(np.float32), wrinkles, res)


def _wrinkle_maps(rng, s: FaceShape, a, h, grid, res) -> dict:
    lines = lambda phase, period, sharp=6: np.abs(np.cos(np.pi * phase / period)) ** sharp  # noqa: E731
    wobble = 0.8 * _blurred_noise(rng, grid, 6.0 / res)
    rel = h - s.brow_h + wobble + 0.02 * a ** 2 / 10.0
    forehead = lines(rel, 7.0, 8) * sigmoid((rel - 8.0) / 1.5) * sigmoid((s.hairline_h - 10 - h) / 3.0)
    out = {
        "forehead_centre": forehead * np.exp(-0.5 * (a / 22.0) ** 2),
        "forehead_lateral": forehead * gauss2(a, h, s.eye_a + 8.0, s.brow_h + 18, 16.0, 14.0),
        "forehead_grief": lines(rel, 5.0, 10) * gauss(a, h, 0, s.brow_h + 16, 9.0, 8.0),
        "glabella": (np.exp(-0.5 * ((np.abs(a) - 4.0) / 0.6) ** 2)
                     * gauss(a, h, 0, s.brow_h - 2.0, 10.0, 6.0)),
        "nose": lines(h + 0.3 * np.abs(a), 3.0, 6) * gauss(a, h, 0, s.eye_h - 6.0, 9.0, 5.0),
    }
    crow = np.zeros(grid, np.float32)
    for sign in (-1, 1):
        ca = sign * (s.eye_a + s.eye_half_width + 4.0)
        angle = np.arctan2(h - s.eye_h, (a - ca) * sign)
        r = np.hypot(a - ca, h - s.eye_h)
        crow += (np.abs(np.sin(6.0 * angle)) ** 8 * np.exp(-0.5 * ((r - 6.0) / 4.0) ** 2)
                 * (np.cos(angle) > -0.2))
    out["crows_feet"] = crow
    t = np.clip((s.nose_base_h + 2.0 - h) / (s.nose_base_h - s.mouth_h + 12.0), 0, 1)
    curve_a = s.ala_a + 3.0 + (s.mouth_half_width + 5.0 - s.ala_a - 3.0) * t ** 0.8
    along = (h < s.nose_base_h + 4.0) & (h > s.mouth_h - 14.0)
    out["nasolabial"] = np.exp(-0.5 * ((np.abs(a) - curve_a) / 1.0) ** 2) * along
    dimple = np.clip(_blurred_noise(rng, grid, 1.2 / res), 0.0, None)
    out["chin"] = np.clip(dimple * 0.6, 0, 1) * gauss(a, h, 0, s.chin_h, 14.0, 9.0)
    out["lip_lines"] = lines(a, 1.6, 10) * gauss(a, h, 0, s.mouth_h, 0.8 * s.mouth_half_width, 7)
    return {k: np.clip(v, 0, 1).astype(np.float32) for k, v in out.items()}


def albedo_resolution_mm(resolution: tuple[int, int]) -> float:
    """An albedo sampling a little finer than the UV map's."""
    from .scan import CYLINDER_HEIGHT_RANGE_MM
    map_mm = (CYLINDER_HEIGHT_RANGE_MM[1] - CYLINDER_HEIGHT_RANGE_MM[0]) / resolution[0]
    return float(np.clip(round(0.75 * map_mm, 3), 0.18, 1.0))


def wrinkle_weights(weights: Mapping[int, float]) -> dict[str, float]:
    """Darkening of each wrinkle map for the given AU activations."""
    out: dict[str, float] = {}
    for code, w in weights.items():
        for name, gain in WRINKLES.get(code, ()):
            out[name] = out.get(name, 0.0) + gain * w
    for (i, j), items in INTERACTION_WRINKLES.items():
        wij = weights.get(i, 0.0) * weights.get(j, 0.0)
        for name, gain in items:
            out[name] = out.get(name, 0.0) + gain * wij
    return {k: v for k, v in out.items() if v > 1e-4}


def _draw_irises(shape: FaceShape, pixels_a, pixels_h, colour, gaze_mm):
    """Overwrite sclera pixels that fall on an iris (in place on ``colour``)."""
    inside, side_a = eye_aperture(shape, pixels_a, pixels_h)
    centre_a = side_a + gaze_mm[0]
    centre_h = shape.eye_h + gaze_mm[1]
    da, dh = pixels_a - centre_a, pixels_h - centre_h
    r = np.hypot(da, dh) / IRIS_RADIUS_MM
    angle = np.arctan2(dh, da)
    on = (r < 1.0) & (inside > -0.2)
    streak = 0.78 + 0.22 * np.sin(14 * angle + 2.5 * np.sin(5 * angle)) * (r > 0.4)
    iris = np.asarray(shape.iris_rgb, np.float32)[None] * streak[:, None]
    iris *= (1.0 - 0.45 * np.clip((r - 0.82) / 0.18, 0, 1))[:, None]       # limbal ring
    iris[r < PUPIL_RADIUS_MM / IRIS_RADIUS_MM] = (0.03, 0.03, 0.03)
    glint = np.hypot(da - 1.2, dh - 1.2) < 0.6
    iris[glint] = (0.95, 0.95, 0.95)
    blend = np.clip((inside[:, None] + 0.2) / 0.3, 0, 1)
    colour[on] = colour[on] * (1 - blend[on]) + iris[on] * blend[on]


def render_texture(shape: FaceShape, albedo: Albedo, uvs: np.ndarray, faces_vt: np.ndarray,
                   faces_v: np.ndarray, params: np.ndarray, normals: np.ndarray,
                   resolution: tuple[int, int], *, weights: Mapping[int, float],
                   light_dir: np.ndarray, gain: float, gaze_mm=(0.0, 0.0),
                   rng: np.random.Generator | None = None, noise_level: float = 1.5,
                   specular: float = 0.0, pod_gain: float = 0.0,
                   left_pod: np.ndarray | None = None) -> np.ndarray:
    """Render one frame's cylindrical UV texture map.

    Parameters
    ----------
    shape : FaceShape
    albedo : Albedo
    uvs : (n_uv, 2) float array, OBJ texture coordinates
    faces_vt, faces_v : (n_faces, 3) int arrays
    params : (n_vertices, 2) float array, canonical ``(a_mm, h_mm)`` per vertex
    normals : (n_vertices, 3) float array, unit normals in the camera frame
    resolution : (rows, cols)
    weights : mapping code -> float
        AU activations (for wrinkles).
    light_dir : (3,) unit vector
    gain : float
        Exposure.
    gaze_mm : (da, dh)
        Iris offset (eye codes 61-64).
    rng : numpy Generator, optional
        For sensor noise (none if not given).
    noise_level : float
        Sensor noise standard deviation in 8-bit levels.
    specular : float
        Peak of a Blinn-Phong specular lobe, ``specular * max(n.h, 0)^SHININESS``
        with ``h`` the half vector of the light and the camera (+z) in the
        camera frame, so highlights move over the skin as the head turns.
    pod_gain : float
        White-balance mismatch of the left pod: its pixels' RGB are scaled by
        ``(1 + g, 1, 1 - g)``.
    left_pod : (n_faces,) bool, optional
        Which faces the left pod scanned (needed when ``pod_gain`` != 0).

    Returns
    -------
    (rows, cols, 3) uint8, black where no triangle covers the pixel.
    """
    rows, cols = int(resolution[0]), int(resolution[1])
    attrs = np.concatenate([params, normals], axis=1)
    face_index, per_pixel = rasterise_interpolate(uv_to_px(uvs, (rows, cols)), faces_vt,
                                                  faces_v, attrs, (rows, cols))
    covered = face_index >= 0
    pa, ph = per_pixel[..., 0], per_pixel[..., 1]
    map_x, map_y = albedo.param_to_px(pa, ph)
    mx, my = map_x.astype(np.float32), map_y.astype(np.float32)
    colour = cv2.remap(albedo.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    opening = min(1.0, sum(weights.get(c, 0.0) * k for c, k in MOUTH_OPENING.items()))
    if opening > 0.02:
        teeth = cv2.remap(albedo.wrinkles["teeth"], mx, my, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0) * np.float32(opening)
        colour += (np.float32([0.80, 0.76, 0.68]) - colour) * teeth[..., None]
    darkening = None
    for name, w in wrinkle_weights(weights).items():
        layer = albedo.wrinkles[name] * np.float32(w)
        darkening = layer if darkening is None else darkening + layer
    if darkening is not None:
        dark = cv2.remap(np.clip(darkening, 0, 0.8), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        colour *= (1.0 - dark)[..., None]
    eye_rows = covered & (np.abs(ph - shape.eye_h) < IRIS_RADIUS_MM + 4.0)
    if eye_rows.any():
        sub = colour[eye_rows]
        _draw_irises(shape, pa[eye_rows], ph[eye_rows], sub, gaze_mm)
        colour[eye_rows] = sub
    if pod_gain and left_pod is not None:
        left = covered & np.asarray(left_pod, bool)[np.maximum(face_index, 0)]
        colour[left] *= np.float32([1.0 + pod_gain, 1.0, 1.0 - pod_gain])
    n = per_pixel[..., 2:5]
    length = np.sqrt(np.einsum("...k,...k->...", n, n))
    diffuse = np.clip(n @ np.asarray(light_dir, np.float32), 0.0, None) / np.maximum(length, 1e-6)
    # interpolated normals are zero outside the mesh, so uncovered pixels go black here
    shade = (0.35 + 0.75 * diffuse) * (np.float32(gain * 255.0) * covered)
    out = colour * shade[..., None]
    if specular > 0:
        half = np.asarray(light_dir, np.float64) + np.array([0.0, 0.0, 1.0])
        half = (half / np.linalg.norm(half)).astype(np.float32)
        lobe = np.clip(n @ half, 0.0, None) / np.maximum(length, 1e-6)
        # white highlight, independent of the albedo (dielectric surface reflection)
        out += (np.float32(specular * gain * 255.0) * lobe ** np.float32(SHININESS)
                * covered)[..., None]
    if rng is not None and noise_level > 0:
        # uniform noise of the same standard deviation: 5x cheaper than Gaussian
        noise = rng.random(out.shape, dtype=np.float32)
        noise -= np.float32(0.5)
        noise *= np.float32(noise_level * np.sqrt(12.0))
        noise *= covered[..., None]
        out += noise
    out += np.float32(0.5)
    return np.clip(out, 0, 255, out=out).astype(np.uint8)
