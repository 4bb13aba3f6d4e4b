"""The paper preset's sequence design: 519 sequences reproducing Table 1.

The paper reports 519 sequences from 10 people (4 FACS experts with 80-97
sequences each, 6 non-experts with 19-38), 1184 AUs in all, and Table 1's
count of each code (each code counted once per sequence it is coded in).
The real per-sequence list is not public, so we design one:

1. a pool of plausible combinations: every single code, the Table-2
   combos, the six basic emotions' prototypes (Ekman), non-additive pairs,
   mouth actions with lips apart (``+25``) and jaw drop (``+25+26``),
   chin-raiser (17) combinations, nose and eye-region groups, and the real
   folder names known from the public release (``20+16+25+26``, ``24+17``,
   ``28+25+26``, ``1+2+4+5+11+17+38``);
2. an integer program (``scipy.optimize.milp``) choosing how many
   subjects perform each combination (at most one per subject, so at most
   10) such that every Table-1 total is met exactly and the sequence count
   is 519, with the must-have combos at least once and a cost on using a
   combination more than four times (spreading the design);
3. a greedy assignment of combinations to subjects (largest remaining
   quota first, complex combinations first, so the experts perform most of
   them), which never gives a subject the same combination twice.

Folder names are the bare numbers; a deterministic ~6% of the multi-code
folders are written unsorted, as in the real corpus.
"""
from __future__ import annotations

import functools
from importlib import resources

import numpy as np
import pandas as pd

from ..errors import ParameterError
from .presets import EXPERTS, PAPER_SUBJECTS, TABLE2_COMBOS

#: Sequences per subject (4 experts 80-97, 6 non-experts 19-38; 519 in all).
SEQUENCES_PER_SUBJECT: dict[str, int] = {
    "Gwenda": 97, "Helen": 88, "Kornelia": 80, "Michaela": 93,
    "Adrian": 19, "Darren": 27, "Eva": 31, "James": 24, "Joe": 38, "Nat": 22,
}
assert sum(SEQUENCES_PER_SUBJECT.values()) == 519

#: Folder names of the real corpus that are not in ascending order.
UNSORTED_FOLDERS = ("20+16+25+26", "24+17", "28+25+26", "16+10+25", "12+10")

EMOTIONS = (
    "6+12", "6+12+25", "6+12+25+26",                         # happiness
    "1+4+15", "1+4+15+17", "1+4+11+15",                      # sadness
    "1+2+5+26", "1+2+5+25+26", "1+2+5+25+27",                # surprise
    "1+2+4+5+7+20+25+26", "1+2+4+5+20+25+26",               # fear
    "4+5+7+23", "4+5+7+17+23", "4+5+7+24", "4+5+7+10+22+23+25",  # anger
    "9+15+16", "9+10+17", "9+10+16+25",                      # disgust
    "12+14",                                                 # contempt
)
_REQUIRED = TABLE2_COMBOS + EMOTIONS + ("20+16+25+26", "24+17", "28+25+26", "1+2+4+5+11+17+38")

_EXTRA = (
    "1+2", "1+4", "4+5", "4+7", "1+2+5", "1+2+4", "1+2+4+5", "6+7", "4+5+7", "6+43", "7+43",
    "1+2+26", "5+26", "5+25+26", "1+2+25+27", "25+27", "6+7+12", "4+6+7+9+10",
    "9+10", "9+17", "9+38", "10+38", "9+39", "4+9", "4+9+10", "38+25", "9+10+38", "39+17",
    "10+17", "10+15+17", "15+17", "17+23", "17+24", "17+23+24", "14+17", "12+17", "4+17",
    "10+17+23", "10+17+24", "12+15+17", "17+22", "17+28", "4+7+17", "7+17+23",
    "12+15", "10+12", "10+12+25", "10+14", "10+20+25", "10+11", "11+25", "10+11+25",
    "9+16+25", "15+16+25", "16+25+26", "20+25+26", "18+22", "18+22+25", "22+25+26",
    "12+23", "12+24", "12+16+25", "10+16+25+26", "12+25+26", "6+12+17", "11+12",
    "20+21", "21+25", "21+25+26", "13+25", "12+13", "19+25+26", "29+25+26", "30+25+26",
    "32+25", "36+17", "37+25", "18+17", "14+23", "14+24", "20+23", "10+23+25",
    "12+26", "1+2+12", "7+12", "4+10", "15+23", "16+26", "10+16",
)
_MOUTH = (10, 12, 13, 14, 15, 16, 18, 19, 20, 22, 23, 24, 28, 32, 36, 37, 9, 11, 38)


def _key(combo) -> tuple[int, ...]:
    return tuple(sorted({int(c) for c in (combo.split("+") if isinstance(combo, str) else combo)}))


def table1_totals() -> pd.Series:
    """The paper's Table 1: occurrences of each code (index: code)."""
    with resources.files("d3dfacs.catalog").joinpath("table1_au_frequencies.csv").open() as f:
        table = pd.read_csv(f)
    return table.set_index("au")["total"].astype(int)


def candidate_pool() -> list[tuple[int, ...]]:
    """Every combination the design may use (sorted code tuples)."""
    codes = [int(c) for c in table1_totals().index]
    pool = [(c,) for c in codes]
    pool += [_key(c) for c in _REQUIRED + _EXTRA]
    pool += [_key((m, 25)) for m in _MOUTH] + [_key((m, 25, 26)) for m in _MOUTH]
    pool.append((25, 26))
    out = list(dict.fromkeys(pool))
    unknown = sorted({c for combo in out for c in combo} - set(codes))
    if unknown:
        raise ParameterError(f"synth design: codes {unknown} are not in Table 1")
    return out


@functools.lru_cache(maxsize=1)
def _solve_counts() -> tuple[tuple[tuple[int, ...], int], ...]:
    from scipy.optimize import Bounds, LinearConstraint, milp
    totals = table1_totals()
    pool = candidate_pool()
    codes = list(totals.index)
    n_subjects = len(SEQUENCES_PER_SUBJECT)
    n = len(pool)
    incidence = np.zeros((len(codes), n))
    for j, combo in enumerate(pool):
        for c in combo:
            incidence[codes.index(c), j] = 1.0
    required = {_key(c) for c in _REQUIRED}
    # x = [base (<= 4 copies, free), extra (further copies, cost 1)] per combo
    a_eq = np.hstack([incidence, incidence])
    count_row = np.ones((1, 2 * n))
    lower = np.array([1.0 if combo in required else 0.0 for combo in pool] + [0.0] * n)
    upper = np.array([4.0] * n + [n_subjects - 4.0] * n)
    # a small preference for simpler combinations breaks ties stably
    size = np.array([len(c) for c in pool], dtype=float)
    cost = np.concatenate([0.001 * size, 1.0 + 0.001 * size])
    result = milp(cost, integrality=np.ones(2 * n),
                  bounds=Bounds(lower, upper),
                  constraints=[LinearConstraint(a_eq, totals.values, totals.values),
                               LinearConstraint(count_row, 519, 519)])
    if not result.success:
        raise ParameterError(f"synth design: no design meets Table 1 ({result.message})")
    x = np.round(result.x).astype(int)
    counts = x[:n] + x[n:]
    return tuple((combo, int(k)) for combo, k in zip(pool, counts) if k > 0)


def _assign(counts) -> dict[str, list[tuple[int, ...]]]:
    remaining = dict(SEQUENCES_PER_SUBJECT)
    order = {name: i for i, name in enumerate(PAPER_SUBJECTS)}
    assigned: dict[str, list] = {name: [] for name in SEQUENCES_PER_SUBJECT}
    # complex and widely shared combinations first, so experts take most of them
    for combo, k in sorted(counts, key=lambda ck: (-len(ck[0]), -ck[1], ck[0])):
        chosen = sorted(remaining, key=lambda s: (-remaining[s], s not in EXPERTS, order[s]))[:k]
        if len(chosen) < k or any(remaining[s] <= 0 for s in chosen):
            raise ParameterError("synth design: subject quotas cannot be met")
        for s in chosen:
            assigned[s].append(combo)
            remaining[s] -= 1
    if any(remaining.values()):
        raise ParameterError("synth design: subject quotas not filled")
    return assigned


def _folder(combo: tuple[int, ...], subject: str) -> str:
    bare = "+".join(map(str, combo))
    for name in UNSORTED_FOLDERS + TABLE2_COMBOS:
        if _key(name) == combo:
            return name
    from .naming import stable_key
    if len(combo) >= 2 and stable_key(f"{subject}/{bare}") % 16 == 0:
        return "+".join(map(str, combo[1:] + combo[:1]))   # e.g. 12+25 -> 25+12
    return bare


@functools.lru_cache(maxsize=8)
def _design(seed: int) -> pd.DataFrame:
    from .naming import draw_codes, sequence_seed
    assigned = _assign(_solve_counts())
    rows = []
    for subject in PAPER_SUBJECTS:
        for combo in sorted(assigned[subject], key=lambda c: (len(c), c)):
            folder = _folder(combo, subject)
            rng = np.random.default_rng(sequence_seed(seed, subject, folder))
            rows.append({"subject": subject, "sequence": folder,
                         "codes": draw_codes(folder, rng), "n_codes": len(combo)})
    return pd.DataFrame(rows)


def paper_design(seed: int = 0) -> pd.DataFrame:
    """The 519 sequences of the paper preset, without rendering anything.

    Parameters
    ----------
    seed : int
        Seeds the intensities and laterality of the peak-frame codes; the
        combinations and their assignment to subjects do not depend on it.

    Returns
    -------
    pandas.DataFrame
        Columns ``subject, sequence`` (folder name), ``codes`` (peak FACS
        string), ``n_codes``.
    """
    return _design(int(seed)).copy()
