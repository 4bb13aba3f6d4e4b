"""Corpus presets: who performs which sequences, and at what size.

=======  ========  ==========  ======  ========  ===========
preset   subjects  sequences   frames  vertices  UV map
=======  ========  ==========  ======  ========  ===========
tiny     2         3 each      10      ~2K       128x160
small    3         9 each      26      ~10K      512x640
table2   4         8 (Tab. 2)  65      ~30K      1024x1280
paper    10        519         ~90     ~30K      1024x1280
=======  ========  ==========  ======  ========  ===========

Each sequence is ``(subject, folder, codes)``: ``folder`` is the directory
name as D3DFACS writes it (bare numbers joined by ``+``, sometimes
unsorted) and ``codes`` the peak-frame FACS string with intensities and
laterality, or ``None`` to draw intensities from the seed.
"""
from __future__ import annotations

from dataclasses import dataclass

#: The 8 sequences of the paper's Table 2, as folder names.
TABLE2_COMBOS: tuple[str, ...] = (
    "1+2+4+5+20+25", "20+23+25", "9+10+25", "18+25",
    "16+10+25", "12+10", "4+7+17+23", "1+4+15",
)

#: The D3DFACS subjects (first names) and the 4 FACS experts.
PAPER_SUBJECTS: tuple[str, ...] = ("Adrian", "Darren", "Eva", "Gwenda", "Helen",
                                   "James", "Joe", "Kornelia", "Michaela", "Nat")
EXPERTS: frozenset[str] = frozenset({"Gwenda", "Helen", "Kornelia", "Michaela"})

#: Synthetic demographics matching the paper (6 women, 4 men, aged 23-41,
#: mean 29.3). Which real subject is which is not public: these are assumed.
DEMOGRAPHICS: dict[str, tuple[str, int]] = {
    "Adrian": ("M", 23), "Darren": ("M", 41), "Eva": ("F", 27), "Gwenda": ("F", 31),
    "Helen": ("F", 26), "James": ("M", 29), "Joe": ("M", 33), "Kornelia": ("F", 28),
    "Michaela": ("F", 25), "Nat": ("F", 30),
}

Sequence = tuple[str, str, "str | None"]


@dataclass(frozen=True)
class Preset:
    """A corpus recipe.

    Attributes
    ----------
    name : str
    sequences : tuple of (subject, folder, codes or None), or None
        ``None`` means the paper design (:func:`d3dfacs.synth.design.paper_design`).
    n_frames : int
        Frames per sequence (before ``frame_jitter``).
    frame_jitter : int
        Sequence lengths vary uniformly by up to this many frames.
    n_vertices : int
        Approximate vertices per mesh.
    resolution : (rows, cols)
        UV map size.
    """

    name: str
    sequences: tuple[Sequence, ...] | None
    n_frames: int
    n_vertices: int
    resolution: tuple[int, int]
    frame_jitter: int = 0
    description: str = ""


_TINY = (
    ("Joe", "12", "12D"), ("Joe", "4", "4D"), ("Joe", "26+25", "25C+26D"),
    ("Eva", "1", "1D"), ("Eva", "20", "20D"), ("Eva", "16+10+25", "L10B+16C+25C"),
)

_SMALL = (
    ("Gwenda", "1+2+4+5+20+25", None), ("Gwenda", "20+23+25", None),
    ("Gwenda", "9+10+25", None), ("Gwenda", "4+7+17+23", None), ("Gwenda", "1+4+15", None),
    ("Gwenda", "1+2", None), ("Gwenda", "43", "43"), ("Gwenda", "6+12", None),
    ("Gwenda", "61", "61"),
    ("Joe", "18+25", None), ("Joe", "16+10+25", None), ("Joe", "12", "12D"),
    ("Joe", "26", "26D"), ("Joe", "4", "4D"), ("Joe", "10+17", None), ("Joe", "14", None),
    ("Joe", "24+17", None), ("Joe", "9", None),
    ("Eva", "12+10", None), ("Eva", "1", "1D"), ("Eva", "20", "20D"), ("Eva", "15", None),
    ("Eva", "12+15", None), ("Eva", "25+26", None), ("Eva", "2", None), ("Eva", "5", None),
    ("Eva", "28+25+26", None),
)

_TABLE2 = tuple((subject, combo, None) for subject, combo in zip(
    ("Gwenda", "Gwenda", "Helen", "Helen", "Kornelia", "Kornelia", "Michaela", "Michaela"),
    TABLE2_COMBOS))

PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", _TINY, n_frames=10, n_vertices=2000, resolution=(128, 160),
                   description="2 subjects x 3 sequences, for unit tests (seconds)"),
    "small": Preset("small", _SMALL, n_frames=26, n_vertices=10000, resolution=(512, 640),
                    description="3 subjects x 9 sequences incl. the 8 Table-2 combos (the demo)"),
    "table2": Preset("table2", _TABLE2, n_frames=65, n_vertices=30000, resolution=(1024, 1280),
                     description="the 8 sequences of the paper's Table 2, ~65 frames each"),
    "paper": Preset("paper", None, n_frames=90, n_vertices=30000, resolution=(1024, 1280),
                    frame_jitter=8,
                    description="10 subjects, 519 sequences reproducing Table 1 (1184 AUs)"),
}


def get_preset(preset: "str | Preset") -> Preset:
    """Look a preset up by name (or pass one through)."""
    from ..errors import ParameterError
    if isinstance(preset, Preset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ParameterError(f"synth: unknown preset {preset!r}; choose from "
                             f"{', '.join(PRESETS)}") from None
