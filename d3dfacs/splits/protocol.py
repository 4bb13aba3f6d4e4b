"""Protocols: how subjects are split into folds (``loso``, ``kfold:K``,
``holdout:F``) or the user's own ``subject,fold`` table (``fixed``).

Parsing the protocol is its own concept because the CLI, :func:`make_splits`
and the folder's README all name a protocol the same way (``str(protocol)``).
"""
from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError, ParameterError


@dataclass(frozen=True)
class Protocol:
    """A parsed ``--protocol`` (or ``fixed`` for a ``--fixed`` table)."""

    kind: str
    k: int = 0
    fraction: float = 0.0

    def __str__(self) -> str:
        if self.kind == "kfold":
            return f"kfold:{self.k}"
        if self.kind == "holdout":
            return f"holdout:{self.fraction:g}"
        return self.kind


def parse_protocol(text: "str | Protocol") -> Protocol:
    """``"loso"``, ``"kfold:5"``, ``"holdout:0.3"`` or ``"fixed"``.

    Raises
    ------
    ParameterError
        Unknown protocol, K not an integer >= 2, a fraction outside (0, 1).
    """
    if isinstance(text, Protocol):
        return text
    kind, sep, value = str(text).strip().partition(":")
    if kind in ("loso", "fixed") and not sep:
        return Protocol(kind)
    if kind == "kfold" and sep:
        try:
            k = int(value)
        except ValueError:
            raise ParameterError(f"protocol {text!r}: K must be an integer, e.g. kfold:5") from None
        if k < 2:
            raise ParameterError(f"protocol {text!r}: K must be at least 2")
        return Protocol("kfold", k=k)
    if kind == "holdout" and sep:
        try:
            fraction = float(value)
        except ValueError:
            raise ParameterError(f"protocol {text!r}: the test fraction must be a number, "
                                 "e.g. holdout:0.3") from None
        if not 0.0 < fraction < 1.0:
            raise ParameterError(f"protocol {text!r}: the test fraction {fraction:g} is "
                                 "outside (0, 1)")
        return Protocol("holdout", fraction=fraction)
    raise ParameterError(f"protocol {text!r}: use loso, kfold:K, holdout:FRACTION or "
                         "--fixed FILE")


def read_fixed(path: "str | os.PathLike") -> dict[str, int]:
    """Read a ``subject,fold`` CSV (as BP4D and DISFA publish their folds).

    Folds are integers >= 0; ``-1`` means "always in train, never tested".

    Raises
    ------
    InputError
        Naming the file and line: no ``subject,fold`` header, a fold that is
        not an integer, a subject listed twice, an empty subject.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as error:
        raise InputError(f"cannot read the fixed folds file: {error.strerror}", path) from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or [h.strip().lower() for h in header[:2]] != ["subject", "fold"]:
        raise InputError("expected a header 'subject,fold'", path, line=1)
    folds: dict[str, int] = {}
    for number, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < 2 or not row[0].strip():
            raise InputError("expected 'subject,fold'", path, line=number)
        subject, fold = row[0].strip(), row[1].strip()
        try:
            value = int(fold)
        except ValueError:
            raise InputError(f"fold {fold!r} of {subject!r} is not an integer", path,
                             line=number) from None
        if value < -1:
            raise InputError(f"fold {value} of {subject!r}: folds are >= 0 (-1 = always train)",
                             path, line=number)
        if subject in folds:
            raise InputError(f"subject {subject!r} is listed twice", path, line=number)
        folds[subject] = value
    if not folds:
        raise InputError("no subject rows", path)
    return folds


__all__ = ["Protocol", "parse_protocol", "read_fixed"]
