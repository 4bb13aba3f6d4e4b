"""Side (L/R/U/T/B/A) and intensity (A-E) letters in queries, against a
brute-force matcher written from the FACS reading of a token.

A token names a code number and, where it writes them, a side and an
intensity: ``L4`` is AU4 coded on the left only, ``4D`` AU4 at intensity D
(any side), ``4`` AU4 however coded. The oracle checks each sequence's
coded tokens one by one in Python; the store answers from its bitmask and
``au_codes`` columns.
"""
from __future__ import annotations

import itertools
import subprocess
import sys

import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.facs import parse_facs

from test_query import build

# The issue's case: L4 and 4D must not return R4B or a bilateral 4D.
TABLE = [
    ("Ann", "4", "L4", [1, 2], 1),
    ("Ann", "4+12", "R4B+12", [1, 2], 1),
    ("Ann", "4+12+25", "4D+L12C+25", [3, 4], 3),
    ("Ben", "4", "L4D", [1, 2], 2),
    ("Ben", "12", "R12+L12B", [5, 6], 5),
    ("Ben", "12+25", "12A+25E", [1, 2, 3], 2),
    ("Cy", "4+9", "4+9C", [1, 2], 1),
    ("Cy", "25", "T25B", [1], 1),
]
EXPERT = {"Ann": True, "Ben": False, "Cy": False}
ROWS = {f"{s}/{f}": parse_facs(c).codes for s, f, c, _, _ in TABLE}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build(tmp_path_factory.mktemp("letters"), TABLE, EXPERT)


def matches(token, coded) -> bool:
    return any(token.code == c.code and (not token.laterality or token.laterality == c.laterality)
               and (not token.intensity or token.intensity == c.intensity) for c in coded)


def oracle(all_of=None, any_of=None, none_of=None, exactly=None):
    out = []
    for sequence_id, coded in ROWS.items():
        ok = True
        if all_of:
            ok &= all(matches(t, coded) for t in parse_facs(all_of).codes)
        if any_of:
            ok &= any(matches(t, coded) for t in parse_facs(any_of).codes)
        if none_of:
            ok &= not any(matches(t, coded) for t in parse_facs(none_of).codes)
        if exactly:
            tokens = parse_facs(exactly).codes
            ok &= ({t.code for t in tokens} == {c.code for c in coded}
                   and all(matches(t, coded) for t in tokens))
        if ok:
            out.append(sequence_id)
    return sorted(out)


POOL = ["4", "L4", "R4", "4D", "L4D", "R4B", "12", "L12", "R12", "12A", "L12B", "L12C",
        "25", "T25", "25E", "9C", "9", "U4"]


def test_the_issue_case(store):
    left4 = sorted(store.sequences(all_of="L4")["sequence_id"])
    assert left4 == oracle(all_of="L4") and len(left4) == 2
    assert {str(c) for sid in left4 for c in ROWS[sid] if c.code == 4} == {"L4", "L4D"}
    four_d = sorted(store.sequences(all_of="4D")["sequence_id"])
    assert four_d == oracle(all_of="4D") and len(four_d) == 2


@pytest.mark.parametrize("key", ["all_of", "any_of", "none_of", "exactly"])
def test_every_filter_honours_side_and_intensity(store, key):
    singles = [(t,) for t in POOL]
    pairs = [p for p in itertools.combinations(POOL, 2)
             if parse_facs(p[0]).codes[0].sort_key != parse_facs(p[1]).codes[0].sort_key]
    checked = 0
    for tokens in singles + pairs[::3]:
        text = "+".join(tokens)
        got = sorted(store.sequences(**{key: text})["sequence_id"])
        assert got == oracle(**{key: text}), (key, text)
        checked += 1
    assert checked > 40


def test_min_intensity_is_at_least_and_combines_with_letters(store):
    # 12 at least B: Ann's L12C, Ben's L12B (R12 uncoded, but L12B counts).
    got = sorted(store.sequences(all_of="12", min_intensity="B")["sequence_id"])
    assert got == sorted(sid for sid, coded in ROWS.items()
                         if any(c.code == 12 and c.intensity_level >= 2 for c in coded))
    # L12 exactly left, at least C: only Ann's L12C.
    got = sorted(store.sequences(all_of="L12", min_intensity="C")["sequence_id"])
    assert len(got) == 1 and any(str(c) == "L12C" for c in ROWS[got[0]])


def test_unknown_or_miscased_subjects_are_one_line_errors(store):
    with pytest.raises(ParameterError, match=r"subject 'ann'.*did you mean 'Ann'\?"):
        store.sequences(subject="ann")
    with pytest.raises(ParameterError, match=r"subject 'Nobody'.*Ann, Ben, Cy"):
        store.sequences(subject=["Ben", "Nobody"])
    assert len(store.sequences(subject="Cy")) == 2


@pytest.mark.slow
def test_the_cli_answers_with_the_letters_and_refuses_unknown_subjects(store):
    run = lambda *a: subprocess.run([sys.executable, "-m", "d3dfacs", *a],
                                    capture_output=True, text=True)
    out = run("query", str(store.url), "L4", "--format", "csv")
    assert out.returncode == 0, out.stderr
    listed = sorted(line.split(",")[0] for line in out.stdout.strip().splitlines()[1:])
    assert listed == oracle(all_of="L4")
    bad = run("query", str(store.url), "--subject", "joe")
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1
    assert "subject 'joe'" in bad.stderr
