"""Action-unit displacements in shape-parameter space, learned from FACS-coded
peak frames: what :meth:`d3dfacs.model.MorphableModel.synthesise` adds to
the neutral parameters to show a FACS combination (the paper's motivation,
animating the model from FACS codes)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Mapping

import numpy as np

from ..errors import ParameterError
from ..facs import as_combo
from .linear import LinearModel

if TYPE_CHECKING:
    from .morphable import MorphableModel

__all__ = ["AUBasis", "learn_au_displacements"]


@dataclass(frozen=True)
class AUBasis:
    """Mean displacement of each action unit in shape-parameter space.

    Attributes
    ----------
    codes : (a,) int
        FACS numbers, ascending.
    displacements : (a, k) float64
        Peak-minus-neutral parameter change attributed to each AU.
    neutral : (k,) float64
        Mean neutral parameters (the base of synthesis).
    counts : (a,) int
        Training sequences in which each AU occurs.
    ridge : float
    residual_rms : float
        RMS over sequences and parameters of the least-squares residual.
    """

    codes: np.ndarray
    displacements: np.ndarray
    neutral: np.ndarray
    counts: np.ndarray
    ridge: float = 0.0
    residual_rms: float = float("nan")

    def __post_init__(self):
        object.__setattr__(self, "codes", np.asarray(self.codes, dtype=np.int64))
        object.__setattr__(self, "displacements",
                           np.asarray(self.displacements, dtype=np.float64))
        object.__setattr__(self, "neutral", np.asarray(self.neutral, dtype=np.float64))
        object.__setattr__(self, "counts", np.asarray(self.counts, dtype=np.int64))
        a, k = self.displacements.shape
        if self.codes.shape != (a,) or self.counts.shape != (a,) or self.neutral.shape != (k,):
            raise ParameterError("AUBasis arrays disagree in shape: codes "
                                 f"{self.codes.shape}, displacements {self.displacements.shape}, "
                                 f"neutral {self.neutral.shape}, counts {self.counts.shape}")

    def weights(self, facs, intensity: float | Mapping = 1.0) -> np.ndarray:
        """(a,) weight of each known AU for a FACS string.

        Parameters
        ----------
        facs : str, FacsCombo or iterable of codes
            Parsed with :func:`d3dfacs.facs.parse_facs`. Side and intensity
            letters (``L12``, ``12C``) are refused with a one-line error
            rather than dropped: the basis holds one symmetric displacement
            per AU, learned at the coded peak, so it can show neither a
            one-sided AU nor a FACS intensity; ``intensity`` scales an AU.
        intensity : float or mapping
            Scale of every AU, or ``{code: scale}`` (codes as int or str;
            AUs not listed get 1.0). 1.0 is the mean training peak.

        Raises
        ------
        ParameterError
            If an AU is not in the basis.
        """
        combo = as_combo(facs)
        lettered = [str(c) for c in combo if c.laterality or c.intensity]
        if lettered:
            raise ParameterError(
                f"{', '.join(lettered)} in {str(facs)!r}: the model holds one symmetric "
                f"displacement per AU, so it cannot honour a side or intensity letter; write "
                f"the bare code and scale it with intensity (--intensity)")
        index = {int(c): i for i, c in enumerate(self.codes)}
        unknown = [n for n in combo.numbers if n not in index]
        if unknown:
            raise ParameterError(
                f"AU {', '.join(map(str, unknown))} in {str(facs)!r} is not in the model's AU "
                f"basis (known: {'+'.join(map(str, self.codes.tolist())) or 'none'})")
        if isinstance(intensity, Mapping):
            scales = {int(str(key)): float(value) for key, value in intensity.items()}
            stray = sorted(set(scales) - set(combo.numbers))
            if stray:
                raise ParameterError(f"intensity given for AU {stray} not in {str(facs)!r}")
        else:
            scales = {n: float(intensity) for n in combo.numbers}
        w = np.zeros(len(self.codes))
        for n in combo.numbers:
            w[index[n]] = scales.get(n, 1.0)
        return w

    def parameters(self, facs, intensity: float | Mapping = 1.0) -> np.ndarray:
        """(k,) shape parameters: ``neutral + Σ weight_a displacement_a``."""
        return self.neutral + self.weights(facs, intensity) @ self.displacements


def learn_au_displacements(model: "MorphableModel | LinearModel", peak_params: np.ndarray,
                           neutral_params: np.ndarray, au_sets: Iterable, *,
                           ridge: float = 1e-3) -> AUBasis:
    """Learn each AU's displacement from FACS-coded peak frames.

    Solves the ridge least-squares problem ``min ||A D - (peak - neutral)||² +
    ridge ||D||²`` where ``A`` is the ``sequences x AUs`` multi-hot design
    matrix, so that combinations (``12+25``) share out their displacement
    among their AUs.

    Parameters
    ----------
    model : MorphableModel or LinearModel
        The shape model the parameters belong to (checked for ``k``).
    peak_params, neutral_params : (n_seq, k) float arrays
        Shape parameters (eq. 4) of each sequence's peak and neutral frames.
    au_sets : sequence of n_seq FACS strings or lists of codes
        The peak frame's coding of each sequence.
    ridge : float
        Tikhonov weight (in units of sequences); keeps AUs that always
        co-occur (a rank-deficient design) solvable.

    Returns
    -------
    AUBasis
    """
    shape = model if isinstance(model, LinearModel) else model.shape
    peak = np.asarray(peak_params, dtype=np.float64)
    neutral = np.asarray(neutral_params, dtype=np.float64)
    if peak.ndim != 2 or peak.shape != neutral.shape:
        raise ParameterError(f"peak_params {peak.shape} and neutral_params {neutral.shape} "
                             "must both be (n_seq, k)")
    if peak.shape[1] != shape.n_components:
        raise ParameterError(f"parameters have k={peak.shape[1]} but the shape model has "
                             f"{shape.n_components} components")
    combos = [as_combo(s) for s in au_sets]
    if len(combos) != peak.shape[0]:
        raise ParameterError(f"{len(combos)} AU sets for {peak.shape[0]} sequences")
    if ridge < 0:
        raise ParameterError(f"ridge must be >= 0, got {ridge}")
    codes = np.array(sorted({n for c in combos for n in c.numbers}), dtype=np.int64)
    if codes.size == 0:
        raise ParameterError("au_sets hold no action units")
    column = {int(c): j for j, c in enumerate(codes)}
    design = np.zeros((len(combos), len(codes)))
    for i, combo in enumerate(combos):
        design[i, [column[n] for n in combo.numbers]] = 1.0
    target = peak - neutral
    gram = design.T @ design + ridge * np.eye(len(codes))
    displacements = np.linalg.solve(gram, design.T @ target)
    residual = target - design @ displacements
    return AUBasis(codes=codes, displacements=displacements, neutral=neutral.mean(axis=0),
                   counts=design.sum(axis=0).astype(np.int64), ridge=float(ridge),
                   residual_rms=float(np.sqrt(np.mean(residual ** 2))))
