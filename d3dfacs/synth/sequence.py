"""A sequence's time course: AU activation profile, head motion, lighting.

Each sequence runs neutral -> onset -> apex -> offset (the paper's
sequences were cut "from onset to peak"; we keep a short neutral lead-in
and part of the offset so that both the neutral reference frame and the
peak exist). The coded peak frame is where the summed activation is
largest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .face import smoothstep


@dataclass(frozen=True)
class SequencePlan:
    """Everything time-dependent in one sequence.

    Attributes
    ----------
    frames : (n,) int array
        Capture frame numbers (from the trimmed range, e.g. 175..264).
    codes : tuple of int
        Active FACS codes.
    weights : (n, n_codes) float array
        Activation of each code at each frame (apex = intensity weight).
    head_pose : (n, 4, 4) float array
        Rigid head motion (mm), applied as ``x' = R x + t``.
    light_dir : (n, 3) float array
        Unit light direction in the head-pose-independent camera frame.
    light_gain : (n,) float array
        Overall exposure of each frame.
    peak_index : int
        0-based index of the coded peak frame.
    """

    frames: np.ndarray
    codes: tuple[int, ...]
    weights: np.ndarray
    head_pose: np.ndarray
    light_dir: np.ndarray
    light_gain: np.ndarray
    peak_index: int

    @property
    def peak_frame(self) -> int:
        return int(self.frames[self.peak_index])

    def weights_at(self, index: int) -> dict[int, float]:
        return {c: float(w) for c, w in zip(self.codes, self.weights[index])}


def activation_profile(n_frames: int, onset: float = 0.15, apex: float = 0.45,
                       apex_end: float = 0.6, offset_end: float = 0.92) -> np.ndarray:
    """Neutral -> onset -> apex -> offset profile in [0, 1].

    Parameters
    ----------
    n_frames : int
    onset, apex, apex_end, offset_end : float
        Phase boundaries as fractions of the sequence.

    Returns
    -------
    (n_frames,) float64 array.
    """
    t = np.linspace(0.0, 1.0, n_frames)
    rise = smoothstep(onset, apex, t)
    fall = 1.0 - 0.85 * smoothstep(apex_end, offset_end, t)
    return rise * fall


def smooth_wander(rng: np.random.Generator, n_frames: int, amplitude: float,
                  n_components: int = 3) -> np.ndarray:
    """A smooth random signal of roughly ``amplitude`` (sum of slow sinusoids)."""
    t = np.arange(n_frames) / 60.0
    out = np.zeros(n_frames)
    for _ in range(n_components):
        freq = rng.uniform(0.15, 0.9)     # Hz: slow postural sway
        out += np.sin(2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi))
    return amplitude * out / np.sqrt(n_components)


def head_motion(rng: np.random.Generator, n_frames: int, rotation_deg: float = 2.0,
                translation_mm: float = 2.0) -> np.ndarray:
    """Small smooth rigid head motion, ``(n_frames, 4, 4)``.

    The rotation pivots about the neck (a point behind and below the face)
    as real heads do, so a nod also translates the face.
    """
    angles = np.stack([smooth_wander(rng, n_frames, rotation_deg) for _ in range(3)], axis=1)
    angles += rng.normal(0.0, rotation_deg, size=3)        # not aligned at frame 0
    shift = np.stack([smooth_wander(rng, n_frames, translation_mm) for _ in range(3)], axis=1)
    shift += rng.normal(0.0, translation_mm, size=3)
    rot = Rotation.from_euler("yxz", angles, degrees=True).as_matrix()
    pivot = np.array([0.0, -90.0, -40.0])
    pose = np.tile(np.eye(4), (n_frames, 1, 1))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = pivot - np.einsum("nij,j->ni", rot, pivot) + shift
    return pose


def lighting(rng: np.random.Generator, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Light direction drifting by several degrees and exposure by a few %."""
    base = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.2, 0.6), 1.0])
    drift = np.stack([smooth_wander(rng, n_frames, 0.12), smooth_wander(rng, n_frames, 0.08),
                      np.zeros(n_frames)], axis=1)
    direction = base + drift
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    gain = 1.0 + smooth_wander(rng, n_frames, 0.05) + 0.01 * rng.standard_normal(n_frames)
    return direction, gain


def plan_sequence(rng: np.random.Generator, codes: tuple[int, ...], apex_weights,
                  n_frames: int, *, first_frame: int | None = None,
                  rotation_deg: float = 2.0, translation_mm: float = 2.0) -> SequencePlan:
    """Draw a sequence's time course.

    Parameters
    ----------
    rng : numpy Generator
        The sequence's own generator.
    codes : tuple of int
    apex_weights : sequence of float
        Apex activation of each code.
    n_frames : int
    first_frame : int, optional
        Capture number of the first frame; drawn if not given so that the
        range rarely starts at 0 and ends below 1000.
    """
    if first_frame is None:
        first_frame = int(rng.integers(1, max(2, 999 - n_frames)))
    frames = first_frame + np.arange(n_frames)
    base = activation_profile(n_frames)
    weights = np.zeros((n_frames, len(codes)))
    t = np.linspace(0.0, 1.0, n_frames)
    for k, w in enumerate(apex_weights):
        lag = rng.uniform(-0.03, 0.03)    # AUs do not start in lockstep
        weights[:, k] = w * np.interp(t - lag, t, base, left=0.0, right=base[-1])
    total = weights.sum(axis=1) if codes else base
    peak_index = int(np.argmax(total))
    pose = head_motion(rng, n_frames, rotation_deg, translation_mm)
    light_dir, gain = lighting(rng, n_frames)
    return SequencePlan(frames, tuple(codes), weights, pose, light_dir, gain, peak_index)
