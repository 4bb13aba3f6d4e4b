"""The ``ingest_errors`` rows: one per problem found in a RAW tree.

Bad input never stops an ingest; each problem becomes a row (``error`` or
``warning``) naming the path, line or byte where known, the stage that
found it and the reason (``schemas/store.md``).
"""
from __future__ import annotations

from datetime import datetime, timezone

from ..errors import InputError
from .paths import _relative


def _error_row(reason: str, stage: str, *, path: str | None = None, line=None, byte=None,
               sequence_id: str | None = None, severity: str = "error") -> dict:
    return {"path": path, "line": line, "byte": byte, "sequence_id": sequence_id,
            "reason": reason, "stage": stage, "severity": severity,
            "at": datetime.now(timezone.utc)}


def _from_input_error(error: InputError, stage: str, raw: str, sequence_id: str | None,
                      severity: str = "error") -> dict:
    return _error_row(error.reason, stage, path=_relative(error.source, raw),
                      line=error.line, byte=error.byte, sequence_id=sequence_id,
                      severity=severity)
