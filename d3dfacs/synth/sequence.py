"""A sequence's time course: AU activation profile, head motion, lighting.

Each sequence runs neutral -> onset -> apex -> offset (the paper's
sequences were cut "from onset to peak"; we keep a short neutral lead-in
and part of the offset so that both the neutral reference frame and the
peak exist). The coded peak frame is where the summed activation is
largest.

**Head pose between sessions** (``Difficulty.session_pose_deg``). Each
sequence is its own capture, and a subject's captures are spread over a
recording of "between 2 and 7 hours per participant", seated in front of a
fixed 3dMD rig with a mirror (the paper, Section 2.2): between captures the
subject re-settles, so the head sits in a different posture relative to the
cameras. By default every sequence draws its own random pose offset
(``rotation_deg``, :func:`head_motion`), so two sessions differ by an
uncontrolled angle. With ``session_pose_deg`` set, every sequence of a
subject after its first (by folder name, the subject's own Step-3
template) starts (first frame) at the subject's first sequence's
first-frame pose turned by a fixed rotation of exactly that
angle (:func:`session_rotation`, pivoting about the neck like
:func:`head_motion`), and keeps its own small motion relative to its first
frame (:func:`rebase_session`); the subject's first sequence is unchanged.
The axis is random but mostly vertical: a head *turn* (yaw), assumed the
dominant difference because the paper does not report it and a seated
subject facing a mirror keeps the eyes level (little roll) and re-settles
the chin less than the turn of the head (the neck's largest range of
motion is axial rotation). The angle itself is a swept parameter, not a
measured value (the paper reports none). The ``flame-ply`` layout, whose
meshes are already registered, keeps only the residual fraction of any head
pose (:func:`d3dfacs.synth.flame.residual_pose`), so there the angle between
sessions is not the requested one.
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
    blink : (n,) float array or None
        Spontaneous-blink lid closure of each frame (0 open .. 1 shut);
        None at ``easy`` difficulty.
    annotated : tuple of int or None
        0-based frames an annotator would mark (neutral, peak, one more);
        None means the first, middle and last frames (``easy``).
    """

    frames: np.ndarray
    codes: tuple[int, ...]
    weights: np.ndarray
    head_pose: np.ndarray
    light_dir: np.ndarray
    light_gain: np.ndarray
    peak_index: int
    blink: np.ndarray | None = None
    annotated: tuple[int, ...] | None = None

    @property
    def peak_frame(self) -> int:
        return int(self.frames[self.peak_index])

    def weights_at(self, index: int) -> dict[int, float]:
        return {c: float(w) for c, w in zip(self.codes, self.weights[index])}

    def blink_at(self, index: int) -> float:
        return 0.0 if self.blink is None else float(self.blink[index])

    def annotated_frames(self) -> tuple[int, ...]:
        """0-based positions of the annotated frames, sorted."""
        n = len(self.frames)
        chosen = self.annotated if self.annotated is not None else (0, n // 2, n - 1)
        return tuple(sorted(set(int(i) for i in chosen)))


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


#: The pivot of head rotations (mm, head frame): behind and below the face.
NECK_PIVOT_MM = np.array([0.0, -90.0, -40.0])
#: Spread of a session rotation's axis away from the vertical (yaw) axis:
#: the x and z components of the unnormalised axis are ``N(0, 0.25)``.
SESSION_AXIS_SPREAD = 0.25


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
    pivot = NECK_PIVOT_MM
    pose = np.tile(np.eye(4), (n_frames, 1, 1))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = pivot - np.einsum("nij,j->ni", rot, pivot) + shift
    return pose


def about_neck(rot: np.ndarray) -> np.ndarray:
    """The rigid pose ``(4, 4)`` rotating by ``rot`` (3, 3) about :data:`NECK_PIVOT_MM`."""
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = NECK_PIVOT_MM - rot @ NECK_PIVOT_MM
    return pose


def session_rotation(rng: np.random.Generator, angle_deg: float) -> np.ndarray:
    """One session's head turn against the first session: ``(4, 4)``, about the neck.

    The rotation angle is exactly ``angle_deg``; the axis is random but
    mostly vertical (yaw, a head turn; :data:`SESSION_AXIS_SPREAD`), the
    sign random.
    """
    axis = np.array([SESSION_AXIS_SPREAD * rng.standard_normal(), 1.0,
                     SESSION_AXIS_SPREAD * rng.standard_normal()])
    axis *= rng.choice([-1.0, 1.0]) / np.linalg.norm(axis)
    rot = Rotation.from_rotvec(np.deg2rad(float(angle_deg)) * axis).as_matrix()
    return about_neck(rot)


def rebase_session(pose: np.ndarray, base: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """A sequence's head motion restarted from ``extra @ base`` at its first frame.

    Parameters
    ----------
    pose : (n, 4, 4) float
        The sequence's own head motion; its motion relative to its first
        frame (``pose[t] @ inv(pose[0])``) is kept.
    base : (4, 4) float
        The first frame's pose of the subject's first sequence.
    extra : (4, 4) float
        The session's rotation (:func:`session_rotation`).

    Returns
    -------
    (n, 4, 4) float64, with ``out[0] @ inv(base) == extra``.
    """
    pose = np.asarray(pose, np.float64)
    return pose @ np.linalg.inv(pose[0]) @ extra @ base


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


#: Capture rate of the 3dMD system used for D3DFACS (frames per second).
CAPTURE_FPS = 60.0
#: A blink: lid closing and reopening times (s), assumed (``schemas/raw_corpus.md``):
#: spontaneous blinks close 40-47% faster than they open (Sforza et al. 2008),
#: i.e. reopening ~1.4-1.5x the closing time for the same excursion; here 1.45x.
BLINK_CLOSE_S, BLINK_OPEN_S = 0.10, 0.145


def au_time_courses(rng: np.random.Generator, apex_weights, difficulty):
    """Each AU's own onset lag, rise time, peak intensity and relaxation.

    Returns
    -------
    profile : callable t (s, array) -> (len(t), k) activations
    t_peak : float
        Time (s) of the coded peak: the largest summed activation.
    """
    apex = np.asarray(apex_weights, np.float64)
    k = len(apex)
    d = difficulty
    own = k if d.per_au_timing else min(k, 1)   # one shared course when switched off
    lag = np.abs(rng.normal(0.0, d.onset_lag_s, own)) if own else np.zeros(0)
    lag -= lag.min() if own else 0.0
    rise = d.rise_median_s * np.exp(d.rise_log_sd * rng.standard_normal(own))
    jitter = rng.uniform(1.0 - d.peak_jitter, 1.0 + 0.5 * d.peak_jitter, own)
    relax = rng.uniform(0.0, d.relax_max, own)
    relax_s = rise * rng.uniform(0.5, 1.5, own)
    if own < k:
        lag, rise, relax, relax_s = (np.repeat(v, k) for v in (lag, rise, relax, relax_s))
        jitter = np.ones(k)
    peak = np.clip(apex * jitter, 0, 1)

    def profile(t):
        t = np.asarray(t, np.float64)[:, None]
        up = smoothstep(lag, lag + rise, t)
        down = relax * smoothstep(lag + rise, lag + rise + relax_s, t)
        return peak * (up - down)

    t = np.linspace(0.0, float(np.max(lag + rise + relax_s, initial=1.0)) + 0.2, 2000)
    t_peak = float(t[np.argmax(profile(t).sum(axis=1))])
    return profile, t_peak


def blinks(rng: np.random.Generator, times_s: np.ndarray, rate_per_min: float) -> np.ndarray:
    """Lid closure of spontaneous blinks (Poisson arrivals) at ``times_s``."""
    out = np.zeros(len(times_s))
    if rate_per_min <= 0 or len(times_s) == 0:
        return out
    span = float(times_s[-1] - times_s[0]) + BLINK_CLOSE_S + BLINK_OPEN_S
    n = rng.poisson(rate_per_min / 60.0 * span)
    for start in times_s[0] - BLINK_CLOSE_S - BLINK_OPEN_S + rng.uniform(0, span, n):
        rel = times_s - start
        closing = smoothstep(0.0, BLINK_CLOSE_S, rel)
        opening = smoothstep(BLINK_CLOSE_S, BLINK_CLOSE_S + BLINK_OPEN_S, rel)
        out = np.maximum(out, closing - opening)
    return out


def annotator_frames(rng: np.random.Generator, total: np.ndarray, peak_index: int) -> tuple:
    """Neutral (first), coded peak, and one onset frame, as an annotator picks.

    The third frame is drawn uniformly among the frames whose summed
    activation is 30-80% of the peak's (mid-onset); the middle frame
    between neutral and peak if there is none.
    """
    n = len(total)
    level = total / max(float(total[peak_index]), 1e-9)
    onset = [i for i in range(1, peak_index) if 0.3 <= level[i] <= 0.8]
    third = int(rng.choice(onset)) if onset else max(1, peak_index // 2)
    chosen = [0, int(peak_index), min(third, n - 1)]
    for extra in (n // 2, n - 1, 1):      # degenerate sequences: any distinct frames
        if len(set(chosen)) < min(3, n):
            chosen.append(extra)
    return tuple(sorted(set(chosen)))


def plan_performance(rng: np.random.Generator, codes: tuple[int, ...], apex_weights,
                     n_frames: int, difficulty, *, first_frame: int | None = None) -> SequencePlan:
    """A sequence as the extract "from onset to peak" of one performance.

    Each AU follows its own time course (:func:`au_time_courses`); the
    extract starts 0.03-0.12 s before the first onset and ends 0.05-0.2 s
    after the coded peak, resampled to ``n_frames`` frames (the presets fix
    the length; real extracts vary around 90 frames at 60 fps). Blinks,
    head motion and lighting run on the same clock.
    """
    if first_frame is None:
        first_frame = int(rng.integers(1, max(2, 999 - n_frames)))
    frames = first_frame + np.arange(n_frames)
    profile, t_peak = au_time_courses(rng, apex_weights, difficulty)
    start = -rng.uniform(0.03, 0.12)
    end = t_peak + rng.uniform(0.05, 0.2)
    times = np.linspace(start, end, n_frames)
    weights = profile(times) if codes else np.zeros((n_frames, 0))
    total = weights.sum(axis=1)
    peak_index = int(np.argmax(total)) if codes else n_frames - 1
    pose = head_motion(rng, n_frames, difficulty.rotation_deg, difficulty.translation_mm)
    light_dir, gain = lighting(rng, n_frames)
    blink = blinks(rng, times, difficulty.blink_per_min)
    annotated = (annotator_frames(rng, total, peak_index) if difficulty.annotator_frames
                 else None)
    return SequencePlan(frames, tuple(codes), weights, pose, light_dir, gain, peak_index,
                        blink=blink, annotated=annotated)
