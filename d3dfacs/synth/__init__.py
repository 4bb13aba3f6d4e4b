"""A synthetic D3DFACS corpus: faces, action units, 3dMD-style scans, textures.

The real corpus is licensed, so tests, the demo and the benchmarks run on
this generator, through the same readers as real data. See
``schemas/raw_corpus.md`` for every file it writes.

>>> from d3dfacs.synth import generate_corpus
>>> manifest = generate_corpus("/tmp/corpus", preset="tiny", seed=0)  # doctest: +SKIP
"""
from __future__ import annotations

from .actions import INTERACTIONS, SUPPORTED_CODES, displacement
from .face import LANDMARK_NAMES, FaceShape, landmark_params, make_subject, neutral_surface
from .frame import Frame, canonical_coordinates, load_groundtruth, render_frame, write_frame_files
from .presets import PAPER_SUBJECTS, PRESETS, TABLE2_COMBOS, Preset
from .writer import CorpusManifest, frame_stem, generate_corpus

__all__ = [
    "generate_corpus", "CorpusManifest", "PRESETS", "Preset", "TABLE2_COMBOS",
    "PAPER_SUBJECTS", "LANDMARK_NAMES", "render_frame", "Frame", "write_frame_files",
    "canonical_coordinates", "load_groundtruth", "make_subject", "FaceShape",
    "neutral_surface", "landmark_params", "displacement", "SUPPORTED_CODES",
    "INTERACTIONS", "frame_stem", "paper_design",
]


def paper_design(seed: int = 0):
    """The paper preset's 519 sequences (see :mod:`d3dfacs.synth.design`)."""
    from .design import paper_design as _design
    return _design(seed)
