"""Which sequence is the template of Step 3 (the paper's global registration).

Every frame of the corpus is registered into the UV frame of one template
sequence's neutral frame; within one subject, into that subject's own. A
plain function of the catalogue's ``sequences`` table, so that the step,
the evaluation and materialise choose the same sequence.
"""
from __future__ import annotations


def default_template(sequences) -> str:
    """The first sequence (by folder) of the first subject (by name).

    Parameters
    ----------
    sequences : pandas.DataFrame
        With ``sequence_id``, ``subject`` and ``folder`` columns.
    """
    first = sequences.sort_values(["subject", "folder"]).iloc[0]
    return str(first["sequence_id"])


def subject_template(sequences, subject: str) -> str:
    """The first sequence (by folder) of ``subject``: its own template."""
    return default_template(sequences[sequences["subject"] == subject])
