"""How hard the synthetic corpus is: ``easy``, ``paper`` and ``hard``.

``easy`` is the generator as it was first written (every AU of a sequence on
one shared activation profile, a bijective lid and lip model, Lambertian
shading only, annotations on the first, middle and last frames): fast, and
bit-for-bit the files of raw-corpus layout version 1, for unit tests.

``paper`` switches on the physical mechanisms of real D3DFACS captures, each
documented with its parameters and source in ``schemas/raw_corpus.md``
("Difficulty"):

- **timing**: each AU of a combination has its own onset lag, rise time and
  peak intensity, drawn from the distributions below, and relaxes by its own
  amount after its own peak; the sequence is the extract "from onset to
  peak" of the performance (the paper, Section 2.2);
- **amplitudes**: the peak displacement of AUs 1, 2, 12, 20, 26 and 27 is
  set in mm (``AMPLITUDE_MM``): brow and lip corners from published marker
  measurements, the jaw from the clinical mouth-opening norm, AU20 assumed;
- **occlusion**: the upper lid slides over the (rigid) eyeball, which is
  hidden from the scan under it (43, blinks, 6, 7); parted lips leave the
  mouth interior as a hole in the scan (each frame is triangulated on its
  own deformed surface, as a scanner does, so triangles never bridge the
  opening); 28 rolls the red lip in, out of sight;
- **appearance**: a specular lobe that moves with head pose, and a colour
  gain mismatch between the two camera pods at the seam;
- **blinks** at a resting rate, and the small head motion of seated subjects;
- **annotation**: the 3 annotated frames are chosen as an annotator would
  (the neutral first frame, the coded peak, one frame of the onset).

At every level ``session_pose_deg`` (default None: each sequence's own
random pose offset) fixes the head rotation between a subject's sessions
(sequences) instead; see :mod:`d3dfacs.synth.sequence`.

``hard`` uses the same mechanisms with larger head motion, more onset
spread, stronger speculars and seam, and more blinks.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ParameterError


@dataclass(frozen=True)
class Difficulty:
    """The mechanism switches and parameters of one difficulty level.

    Attributes
    ----------
    name : str
    per_au_timing : bool
        Own onset, rise and peak per AU (else one shared profile).
    onset_lag_s : float
        Scale (s) of the half-normal onset lag of each AU after the first.
    rise_median_s, rise_log_sd : float
        Rise time (onset to own peak) of each AU: log-normal, median (s) and
        standard deviation of its natural log.
    peak_jitter : float
        Each AU's peak intensity is its coded weight times U(1 - j, 1 + j/2).
    relax_max : float
        After its own peak an AU relaxes by U(0, relax_max) of its peak.
    published_amplitudes : bool
        Scale the AUs of ``AMPLITUDE_MM`` to their published peak excursion.
    occlusion : bool
        Lid and lip occlusion, mouth interior as a hole.
    specular : float
        Peak specular reflectance (fraction of white at full gain; 0 = none).
    pod_gain : float
        Relative colour gain of the left pod against the right (0 = none).
    blink_per_min : float
        Spontaneous blink rate (0 = no blinks).
    rotation_deg, translation_mm : float
        Head-motion amplitude (see :func:`~.sequence.head_motion`).
    annotator_frames : bool
        Annotate neutral, peak and one onset frame (else first, middle, last).
    session_pose_deg : float or None
        Rotation (degrees, about the neck, mostly yaw) of each of a
        subject's sequences after its first against that first one, at
        their first frames (:func:`~.sequence.session_rotation`); None
        keeps each sequence's own random pose offset.
    """

    name: str
    per_au_timing: bool = False
    onset_lag_s: float = 0.0
    rise_median_s: float = 0.0
    rise_log_sd: float = 0.0
    peak_jitter: float = 0.0
    relax_max: float = 0.0
    published_amplitudes: bool = False
    occlusion: bool = False
    specular: float = 0.0
    pod_gain: float = 0.0
    blink_per_min: float = 0.0
    rotation_deg: float = 2.0
    translation_mm: float = 2.0
    annotator_frames: bool = False
    session_pose_deg: float | None = None

    def __post_init__(self):
        angle = self.session_pose_deg
        if angle is not None and not (np.isfinite(angle) and 0.0 <= angle <= 180.0):
            raise ParameterError(f"synth: session_pose_deg must be in [0, 180] degrees, "
                                 f"not {angle!r}")

    @property
    def is_easy(self) -> bool:
        return self.name == "easy"

    def as_dict(self) -> dict:
        """The fields; ``session_pose_deg`` only when set (earlier manifests stay the same)."""
        out = asdict(self)
        if out["session_pose_deg"] is None:
            del out["session_pose_deg"]
        return out


_PAPER = dict(per_au_timing=True, onset_lag_s=0.12, rise_median_s=0.55, rise_log_sd=0.35,
              peak_jitter=0.15, relax_max=0.25, published_amplitudes=True, occlusion=True,
              specular=0.10, pod_gain=0.03, blink_per_min=17.0, rotation_deg=2.0,
              translation_mm=2.0, annotator_frames=True)

DIFFICULTIES: dict[str, Difficulty] = {
    "easy": Difficulty("easy"),
    "paper": Difficulty("paper", **_PAPER),
    "hard": Difficulty("hard", **{**_PAPER, "onset_lag_s": 0.25, "rise_log_sd": 0.5,
                                  "relax_max": 0.4, "specular": 0.2, "pod_gain": 0.06,
                                  "blink_per_min": 26.0, "rotation_deg": 4.0,
                                  "translation_mm": 4.0}),
}


def get_difficulty(difficulty: "str | Difficulty") -> Difficulty:
    """Look a difficulty up by name (or pass one through)."""
    if isinstance(difficulty, Difficulty):
        return difficulty
    try:
        return DIFFICULTIES[str(difficulty)]
    except KeyError:
        raise ParameterError(f"synth: unknown difficulty {difficulty!r}; choose from "
                             f"{', '.join(DIFFICULTIES)}") from None


#: Published peak excursions (mm, 3D, at FACS intensity E) that set the
#: amplitude of these codes' fields at ``paper`` difficulty; sources in
#: ``schemas/raw_corpus.md``. Each value is the norm of the largest
#: displacement of the code's field over the face.
AMPLITUDE_MM: dict[int, float] = {
    1: 10.6,    # brow raise: 10.6 +- 2.5 mm (Jorge Jr. et al. 2012, Vicon, 12 adults)
    2: 10.6,    # outer brow raise, same measurement (brow lifting)
    12: 9.3,    # lip corners in a smile: 9.3 +- 2.8 mm, range 6.5-12.1 (same study)
    20: 8.0,    # lip stretch: assumed (smaller than a smile; no 3D value found)
    26: 15.0,   # jaw drop: assumed a third of the maximal mouth opening (44-51 mm means)
    27: 30.0,   # mouth stretch: assumed two thirds of it, at the chin
}
