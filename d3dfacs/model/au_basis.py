"""Action-unit displacements in shape- and texture-parameter space, learned
from FACS-coded peak frames: what :meth:`d3dfacs.model.MorphableModel.synthesise`
and :meth:`~d3dfacs.model.MorphableModel.synthesise_texture` add to the
neutral parameters to show a FACS combination (the paper's motivation,
animating the model from FACS codes; an AU changes the skin's look too:
wrinkles, the lips' colour, the mouth's inside)."""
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
    texture_displacements : (a, k_I) float64 or None
        The same for the texture parameters ``b_I`` (grey levels); None for
        a basis learnt from shape alone (models saved before schema 2).
    texture_neutral : (k_I,) float64 or None
        Mean neutral texture parameters.
    """

    codes: np.ndarray
    displacements: np.ndarray
    neutral: np.ndarray
    counts: np.ndarray
    ridge: float = 0.0
    residual_rms: float = float("nan")
    texture_displacements: np.ndarray | None = None
    texture_neutral: np.ndarray | None = None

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
        if (self.texture_displacements is None) != (self.texture_neutral is None):
            raise ParameterError("AUBasis needs both texture_displacements and texture_neutral "
                                 "or neither")
        if self.texture_displacements is not None:
            moves = np.asarray(self.texture_displacements, dtype=np.float64)
            neutral = np.asarray(self.texture_neutral, dtype=np.float64)
            if moves.ndim != 2 or moves.shape[0] != a or neutral.shape != (moves.shape[1],):
                raise ParameterError(f"AUBasis texture arrays disagree: displacements "
                                     f"{moves.shape} for {a} AUs, neutral {neutral.shape}")
            object.__setattr__(self, "texture_displacements", moves)
            object.__setattr__(self, "texture_neutral", neutral)

    @property
    def has_texture(self) -> bool:
        """Whether the basis also drives the texture parameters."""
        return self.texture_displacements is not None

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

    def texture_parameters(self, facs, intensity: float | Mapping = 1.0) -> np.ndarray:
        """(k_I,) texture parameters: ``texture_neutral + Σ weight_a texture_displacement_a``.

        Raises
        ------
        ParameterError
            If the basis was learnt without texture parameters.
        """
        if not self.has_texture:
            raise ParameterError("the AU basis holds no texture displacements (learnt from "
                                 "shape alone; rebuild the model)")
        return self.texture_neutral + self.weights(facs, intensity) @ self.texture_displacements


def _check_pair(peak, neutral, k: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    peak = np.asarray(peak, dtype=np.float64)
    neutral = np.asarray(neutral, dtype=np.float64)
    if peak.ndim != 2 or peak.shape != neutral.shape:
        raise ParameterError(f"peak {what} {peak.shape} and neutral {what} {neutral.shape} "
                             "must both be (n_seq, k)")
    if peak.shape[1] != k:
        raise ParameterError(f"{what} have k={peak.shape[1]} but the model has {k} components")
    return peak, neutral


def learn_au_displacements(model: "MorphableModel | LinearModel", peak_params: np.ndarray,
                           neutral_params: np.ndarray, au_sets: Iterable, *,
                           ridge: float = 1e-3, peak_texture: np.ndarray | None = None,
                           neutral_texture: np.ndarray | None = None) -> AUBasis:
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
    peak_texture, neutral_texture : (n_seq, k_I) float arrays, optional
        Texture parameters ``b_I`` of the same frames: the same regression
        then gives each AU's texture displacement (its wrinkles, the lips'
        colour), so synthesis drives appearance as well as shape.

    Returns
    -------
    AUBasis
    """
    shape = model if isinstance(model, LinearModel) else model.shape
    peak, neutral = _check_pair(peak_params, neutral_params, shape.n_components, "parameters")
    texture_pair = None
    if (peak_texture is None) != (neutral_texture is None):
        raise ParameterError("pass both peak_texture and neutral_texture or neither")
    if peak_texture is not None:
        texture_pair = _check_pair(peak_texture, neutral_texture,
                                   np.shape(peak_texture)[-1], "texture parameters")
        if texture_pair[0].shape[0] != peak.shape[0]:
            raise ParameterError(f"{texture_pair[0].shape[0]} texture rows for "
                                 f"{peak.shape[0]} sequences")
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
    texture = {}
    if texture_pair is not None:
        peak_i, neutral_i = texture_pair
        texture = {"texture_displacements": np.linalg.solve(gram, design.T @ (peak_i - neutral_i)),
                   "texture_neutral": neutral_i.mean(axis=0)}
    return AUBasis(codes=codes, displacements=displacements, neutral=neutral.mean(axis=0),
                   counts=design.sum(axis=0).astype(np.int64), ridge=float(ridge),
                   residual_rms=float(np.sqrt(np.mean(residual ** 2))), **texture)
