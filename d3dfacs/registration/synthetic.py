"""Planted-warp sequences: textured images deformed by a known smooth field.

Used by the registration tests and benchmarks to measure how well each
tracker recovers a known warp. Frame 0 is the neutral; frame ``t`` shows
the neutral texture moved by ``alpha(t) * D`` where ``D`` is a sum of
Gaussian bumps and ``alpha`` grows from 0 to 1. Mild brightness drift and
noise make optical flow drift as it does on real data.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PlantedSequence:
    """A synthetic sequence with its true warps.

    Attributes
    ----------
    frames : (n_frames, rows, cols, 3) uint8
    warps : (n_frames, rows, cols, 2) float32
        True warp of each frame to frame 0 (over frame 0's pixels, positions
        in frame t).
    landmarks : (n_frames, 47, 2) float32
        True landmark positions in each frame.
    mask : (rows, cols) bool
        The textured face region (an ellipse) of frame 0.
    """

    frames: np.ndarray
    warps: np.ndarray
    landmarks: np.ndarray
    mask: np.ndarray


def textured_image(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A procedural RGB texture: multi-scale smoothed noise plus blobs.

    Returns
    -------
    (rows, cols, 3) uint8
    """
    rng = np.random.default_rng(seed)
    rows, cols = shape
    scale = min(rows, cols) / 128.0
    out = np.zeros((rows, cols, 3), np.float64)
    for sigma, weight in ((1.2, 0.6), (3.0, 1.0), (8.0, 1.0)):
        noise = rng.normal(size=(rows, cols, 3))
        blurred = cv2.GaussianBlur(noise, (0, 0), sigma * scale)
        out += weight * blurred / blurred.std()
    y, x = np.mgrid[0:rows, 0:cols]
    for _ in range(int(40 * scale)):
        cx, cy = rng.uniform(0, cols), rng.uniform(0, rows)
        radius = rng.uniform(1.5, 5.0) * scale
        colour = rng.normal(size=3) * 1.5
        out += colour * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * radius ** 2))[..., None]
    out = 128 + 28 * out
    return np.clip(out, 0, 255).astype(np.uint8)


def face_landmarks(shape: tuple[int, int]) -> np.ndarray:
    """A face-like layout of 47 landmarks (brows, eyes, nose, mouth).

    10 brow, 12 eye, 9 nose and 16 mouth points, spread over the central
    ~60% of the image.

    Returns
    -------
    (47, 2) float64 ``(x, y)`` px
    """
    rows, cols = shape
    points = []
    for side in (-1, 1):  # brows: 5 each
        for k in range(5):
            points.append((0.5 + side * (0.08 + 0.045 * k), 0.28 - 0.02 * np.sin(np.pi * k / 4)))
    for side in (-1, 1):  # eyes: 6 each around an ellipse
        centre = 0.5 + side * 0.17
        for k in range(6):
            angle = 2 * np.pi * k / 6
            points.append((centre + 0.06 * np.cos(angle), 0.38 + 0.025 * np.sin(angle)))
    for k in range(5):  # nose bridge and tip
        points.append((0.5, 0.40 + 0.045 * k))
    for dx in (-0.07, -0.035, 0.035, 0.07):  # nostrils
        points.append((0.5 + dx, 0.6 - 0.01 * abs(dx) / 0.035))
    for k in range(10):  # outer lip
        angle = 2 * np.pi * k / 10
        points.append((0.5 + 0.14 * np.cos(angle), 0.74 + 0.05 * np.sin(angle)))
    for k in range(6):  # inner lip
        angle = 2 * np.pi * (k + 0.5) / 6
        points.append((0.5 + 0.08 * np.cos(angle), 0.74 + 0.02 * np.sin(angle)))
    points = np.array(points)
    return np.stack([points[:, 0] * cols - 0.5, points[:, 1] * rows - 0.5], axis=1)


def bump_field(points: np.ndarray, shape: tuple[int, int], amplitude_px: float) -> np.ndarray:
    """The planted displacement ``D`` (a sum of Gaussian bumps) at ``points``.

    Parameters
    ----------
    points : (..., 2) float ``(x, y)`` px
    shape : (rows, cols)
    amplitude_px : float
        Largest displacement, roughly.

    Returns
    -------
    (..., 2) float64 px
    """
    rows, cols = shape
    points = np.asarray(points, dtype=np.float64)
    out = np.zeros_like(points)
    # Bumps over mouth (down, widening), brows (up) and one cheek.
    for cx, cy, sx, sy, ax, ay in ((0.5, 0.78, 0.16, 0.10, 0.0, 1.0),
                                   (0.36, 0.74, 0.08, 0.08, -0.6, 0.2),
                                   (0.64, 0.74, 0.08, 0.08, 0.6, 0.2),
                                   (0.5, 0.27, 0.22, 0.08, 0.0, -0.7),
                                   (0.3, 0.55, 0.10, 0.12, 0.4, -0.4)):
        g = np.exp(-0.5 * (((points[..., 0] - cx * cols) / (sx * cols)) ** 2
                           + ((points[..., 1] - cy * rows) / (sy * rows)) ** 2))
        out[..., 0] += amplitude_px * ax * g
        out[..., 1] += amplitude_px * ay * g
    return out


def planted_sequence(shape: tuple[int, int] = (128, 160), n_frames: int = 10, *,
                     amplitude_px: float | None = None, brightness: float = 0.08,
                     noise: float = 2.0, seed: int = 0) -> PlantedSequence:
    """Make a sequence whose true warps to frame 0 are known.

    Parameters
    ----------
    shape : (rows, cols)
    n_frames : int
    amplitude_px : float, optional
        Peak displacement at the last frame; default ``6 * rows / 128``.
    brightness : float
        Relative gain change at the last frame (a slow ramp, plus a smaller
        offset ramp).
    noise : float
        Standard deviation of additive Gaussian noise, grey levels.
    seed : int

    Returns
    -------
    PlantedSequence
    """
    rows, cols = shape
    if amplitude_px is None:
        amplitude_px = 6.0 * rows / 128.0
    rng = np.random.default_rng(seed + 1)
    neutral = textured_image(shape, seed)
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float64)
    grid = np.stack([x, y], axis=-1)
    landmarks0 = face_landmarks(shape)
    frames, warps, landmarks = [], [], []
    for t in range(n_frames):
        alpha = t / max(n_frames - 1, 1)
        # Frame t at pixel q shows neutral point p with p + alpha D(p) = q;
        # solve by fixed-point iteration on the analytic field.
        source = grid.copy()
        for _ in range(30):
            source = grid - alpha * bump_field(source, shape, amplitude_px)
        image = cv2.remap(neutral.astype(np.float32), source[..., 0].astype(np.float32),
                          source[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REFLECT_101)
        gain = 1.0 + brightness * alpha
        image = image * gain + 6.0 * brightness / 0.08 * alpha
        image = image + rng.normal(0.0, noise, image.shape)
        frames.append(np.clip(np.round(image), 0, 255).astype(np.uint8))
        warps.append((grid + alpha * bump_field(grid, shape, amplitude_px)).astype(np.float32))
        landmarks.append(landmarks0 + alpha * bump_field(landmarks0, shape, amplitude_px))
    mask = (((x - 0.5 * (cols - 1)) / (0.36 * cols)) ** 2
            + ((y - 0.52 * (rows - 1)) / (0.40 * rows)) ** 2) <= 1.0
    return PlantedSequence(frames=np.stack(frames), warps=np.stack(warps),
                           landmarks=np.stack(landmarks).astype(np.float32), mask=mask)
