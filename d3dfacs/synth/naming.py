"""Names and seeds of a synthetic corpus: frame file stems, the folder's
codes, the peak FACS string drawn for a folder, and the per-sequence seed.

Below the corpus writer and the paper design and FLAME writers that all
use them, so that none of those imports another for a name.
"""
from __future__ import annotations

import re
import zlib

import numpy as np

from ..errors import ParameterError
from ..facs import parse_facs

# Codes that FACS codes without intensity (action descriptors, eye turns).
_NO_INTENSITY = {19, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 43, 61, 62, 63, 64}
# Codes that are sometimes coded one-sided.
_LATERAL = {1, 2, 4, 6, 7, 10, 12, 14, 15, 20}
_TOKEN_NUMBER = re.compile(r"^[LRUTBA]?(\d{1,3})[A-E]?$")


def stable_key(text: str) -> int:
    """A process-independent 32-bit key of a string (for seeding)."""
    return zlib.crc32(text.encode("utf-8"))


def sequence_seed(seed: int, subject: str, folder: str, *extra: int) -> np.random.SeedSequence:
    """The seed of one sequence's (or one of its frames') random stream."""
    return np.random.SeedSequence([int(seed), stable_key(subject), stable_key(folder), *extra])


def folder_numbers(folder: str) -> list[int]:
    """Code numbers of a folder name or FACS string, in written order."""
    numbers = []
    for token in folder.split("+"):
        match = _TOKEN_NUMBER.match(token.strip())
        if match is None:
            raise ParameterError(f"synth: bad sequence name {folder!r}: token {token!r} "
                                 "is not a FACS code")
        numbers.append(int(match.group(1)))
    return numbers


def draw_codes(folder: str, rng: np.random.Generator, *, lateral_rate: float = 0.08) -> str:
    """Peak-frame FACS string for a folder: intensities (and rarely laterality).

    Parameters
    ----------
    folder : str
        Bare code numbers joined by ``+``.
    rng : numpy Generator
    lateral_rate : float
        Probability that a lateralisable AU is coded ``L`` or ``R``.

    Returns
    -------
    str
        Canonical FACS string, e.g. ``"1C+2C+L12B"``.
    """
    tokens = []
    for code in sorted(set(folder_numbers(folder))):
        intensity = "" if code in _NO_INTENSITY else "BCDE"[
            int(rng.choice(4, p=[0.15, 0.35, 0.32, 0.18]))]
        side = ""
        if code in _LATERAL and rng.random() < lateral_rate:
            side = "L" if rng.random() < 0.5 else "R"
        tokens.append(f"{side}{code}{intensity}")
    return parse_facs("+".join(tokens)).canonical


def frame_stem(folder: str, frame_number: int) -> str:
    """``<combo>_<NNN>``: the file stem of one frame."""
    return f"{folder}_{int(frame_number):03d}"
