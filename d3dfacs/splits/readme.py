"""The README of a splits folder: its provenance for a human reader (the
command, the store's fingerprint, the protocol, AU counts per fold, the
files' SHA-256s).

Its own module because it only describes a :class:`~.write.SplitResult`;
``splits.json`` holds the same facts for programs.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from .frames import NEUTRAL_FRACTION, FrameRule
from .protocol import Protocol

if TYPE_CHECKING:
    from .write import SplitResult


def readme_text(result: SplitResult, protocol: Protocol, rule: FrameRule, source, store,
             files: dict[str, str]) -> str:
    """The README.md text of a written folder (``files``: name -> SHA-256)."""
    codes = result.codes
    table = result.au_counts
    header = "| fold | test subjects | test rows | " + " | ".join(f"AU{c}" for c in codes) + " |"
    lines = [header, "|" + "---|" * (3 + len(codes))]
    tested = result.splits[result.splits["split"] == "test"]
    for fold in result.folds:
        subjects = ", ".join(tested.loc[tested["fold"] == fold, "subject"])
        counts = " | ".join(str(int(table.at[fold, f"au_{c}"])) for c in codes)
        lines.append(f"| {fold} | {subjects} | {int(table.at[fold, 'rows'])} | {counts} |")
    totals = result.labels[[f"au_{c}" for c in codes]].sum()
    lines.append(f"| all | | {len(result.labels)} | "
                 + " | ".join(str(int(totals[f'au_{c}'])) for c in codes) + " |")
    never = sorted(s for s, f in zip(result.splits["subject"], result.splits["fold"])
                   if f == result.folds[0] and s not in set(tested["subject"]))
    described = {
        "loso": "leave one subject out: one fold per subject, in name order",
        "kfold": f"subject-exclusive {protocol.k}-fold, balanced on AU counts by the greedy "
                 "of schemas/splits.md",
        "holdout": f"subject-exclusive holdout, about {protocol.fraction:g} of the frames in "
                   "test (seeded subject order)",
        "fixed": "the folds of a user's subject,fold table",
    }[protocol.kind]
    frames_text = {"peak": "the FACS-coded peak frame of each sequence",
                   "apex": f"the peak frame +/- {rule.k} frame numbers",
                   "all": f"every frame: apex window +/- {rule.k}, neutral lead-in (first "
                          f"{NEUTRAL_FRACTION:g} of the rise) negative, onset/offset positive "
                          "with a linear weight"}[rule.kind]
    out = [
        "# AU-recognition splits", "",
        "Made by d3dfacs; see `schemas/splits.md` for the file formats and rules.", "",
        "## Command", "", "```", result.command, "```", "",
        "(`DIR` is this folder.)", "",
        "## Store", "",
        f"- fingerprint: `{result.fingerprint}` (SHA-256 over the catalogue tables' "
        "SHA-256s: `d3dfacs.store.fingerprint.catalogue_fingerprint`)",
        f"- catalogue version: {store.catalog_version}", "",
        "## Protocol", "",
        f"- `{protocol}`: {described}",
        f"- frames: `{rule}`: {frames_text}",
        f"- labels: {', '.join(f'AU{c}' for c in codes)} (columns `au_<n>`, `int_<n>`)",
        f"- features: `{source}`" if source else "- features: none",
        f"- rows: {len(result.labels)}; folds: {len(result.folds)}; subjects: "
        f"{result.splits['subject'].nunique()}"
        + (f" ({', '.join(never)} only ever train)" if never else ""),
        f"- sequences skipped (no known peak frame): {len(result.skipped)}", "",
        "## Positive test frames per fold", "", *lines, "",
        "## Files (SHA-256)", "",
        *[f"- `{name}`: `{digest}`" for name, digest in sorted(files.items())], "",
    ]
    return "\n".join(out)


__all__ = ["readme_text"]
