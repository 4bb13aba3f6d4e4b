"""Frame rules: which frames of a sequence become label rows (``peak``,
``apex:K``, ``all``), with their phase, weight and positivity.

Its own concept because it is the one place the temporal label rule of
``schemas/splits.md`` is written down in code.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError

#: ``--frames all``: half-width (frames) of the apex window around the peak.
DEFAULT_APEX_HALF_WIDTH = 3
#: ``--frames all``: the first this fraction of the frames before the peak are
#: neutral (the corpus's sequences start at a neutral face).
NEUTRAL_FRACTION = 0.2


@dataclass(frozen=True)
class FrameRule:
    """A parsed ``--frames``: ``peak``, ``apex:K``, ``all`` or ``all:K``."""

    kind: str
    k: int = 0

    def __str__(self) -> str:
        if self.kind == "apex" or (self.kind == "all" and self.k != DEFAULT_APEX_HALF_WIDTH):
            return f"{self.kind}:{self.k}"
        return self.kind


def parse_frames(text: "str | FrameRule") -> FrameRule:
    """Parse ``--frames`` (see ``schemas/splits.md`` for the rules)."""
    if isinstance(text, FrameRule):
        return text
    kind, sep, value = str(text).strip().partition(":")
    if kind == "peak" and not sep:
        return FrameRule("peak")
    if kind in ("apex", "all") and (sep or kind == "all"):
        k = DEFAULT_APEX_HALF_WIDTH
        if sep:
            try:
                k = int(value)
            except ValueError:
                k = -1
            if k < 0:
                raise ParameterError(f"--frames {text!r}: K must be an integer >= 0")
        return FrameRule(kind, k)
    raise ParameterError(f"--frames {text!r}: use peak, apex:K or all (all:K sets the "
                         "apex half-width)")


def frame_phases(frames: np.ndarray, peak: int, first: int, last: int,
                  rule: FrameRule) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which frames a sequence contributes, their phase, weight and positivity."""
    distance = frames - peak
    if rule.kind == "peak":
        keep = distance == 0
    elif rule.kind == "apex":
        keep = np.abs(distance) <= rule.k
    else:
        keep = np.ones(len(frames), dtype=bool)
    frames, distance = frames[keep], distance[keep]
    phase = np.full(len(frames), "apex", dtype=object)
    weight = np.ones(len(frames), dtype=np.float32)
    positive = np.ones(len(frames), dtype=bool)
    if rule.kind == "all":
        k = rule.k
        neutral_from = (1.0 - NEUTRAL_FRACTION) * (peak - first)  # distance before the peak
        before = distance < -k
        neutral = before & (-distance >= neutral_from)
        onset = before & ~neutral
        offset = distance > k
        phase[neutral], phase[onset], phase[offset] = "neutral", "onset", "offset"
        positive[neutral] = False
        span_on = max(neutral_from - k, 1.0)
        weight[onset] = np.clip(1.0 - (-distance[onset] - k) / span_on, 0.0, 1.0)
        span_off = max(float(last - peak) - k + 1.0, 1.0)
        weight[offset] = np.clip(1.0 - (distance[offset] - k) / span_off, 0.0, 1.0)
    return frames, phase, weight, positive


__all__ = ["DEFAULT_APEX_HALF_WIDTH", "FrameRule", "NEUTRAL_FRACTION", "frame_phases",
           "parse_frames"]
