"""Logging: the ``d3dfacs`` logger hierarchy, its command-line setup, and
the one wording of what a job read and wrote.

Every module logs to ``logging.getLogger(__name__)``, a child of
``d3dfacs``; ``-v`` shows INFO (per step and sequence: the prefixes and
arrays read, the prefix, arrays and bytes written, the seconds), ``-vv``
DEBUG. Only the ``d3dfacs`` loggers are raised: other libraries' loggers
(numba, fsspec, asyncio) stay at WARNING, so ``-vv`` is not drowned in
their internals.
"""
from __future__ import annotations

import logging
from typing import Iterable, Mapping

#: The root of the package's loggers.
ROOT = "d3dfacs"
#: One line per record: level, logger, message (standard error, beside the bars).
FORMAT = "%(levelname)s %(name)s: %(message)s"


def verbosity_level(verbose: int) -> int:
    """``-v`` count -> logging level: 0 WARNING, 1 INFO, 2+ DEBUG."""
    return logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG


class BarSafeHandler(logging.StreamHandler):
    """A stream handler that writes through ``tqdm.write``: a progress bar on
    the same stream is cleared before the record and redrawn after it, so a
    log line never lands in the middle of a bar's line."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm
            tqdm.write(self.format(record), file=self.stream)
        except Exception:  # noqa: BLE001 - logging must not raise (as StreamHandler)
            self.handleError(record)


def configure_logging(verbose: int) -> None:
    """Show the ``d3dfacs`` records at the ``-v`` level on standard error.

    As :func:`logging.basicConfig`, a handler (a :class:`BarSafeHandler`) is
    added to the root logger only if it has none, at WARNING; only the
    ``d3dfacs`` logger is raised to INFO/DEBUG, so other packages' INFO and
    DEBUG records stay hidden.
    """
    import sys
    logging.basicConfig(level=logging.WARNING, format=FORMAT,
                        handlers=[BarSafeHandler(sys.stderr)])
    logging.getLogger(ROOT).setLevel(verbosity_level(verbose))


def format_bytes(n: int) -> str:
    """``1234567`` -> ``"1.2 MB"`` (decimal units, as tqdm's byte bars)."""
    value = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if value < 1000 or unit == "GB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    return f"{value:.1f} GB"  # pragma: no cover - the loop returns


def describe_reads(reads: Iterable[str]) -> str:
    """Array paths read, grouped by prefix: ``"p/a (x, y); q/b (z)"``."""
    grouped: dict[str, list[str]] = {}
    for path in reads:
        prefix, _, name = str(path).rpartition("/")
        names = grouped.setdefault(prefix, [])
        if name not in names:
            names.append(name)
    return "; ".join(f"{prefix} ({', '.join(names)})" for prefix, names in grouped.items()) \
        or "nothing"


def describe_writes(prefix: str, writes: Mapping[str, int]) -> str:
    """``"PREFIX (a, b: 1.2 MB)"``: the arrays written and their decoded bytes."""
    if not writes:
        return f"{prefix} (nothing)"
    return f"{prefix} ({', '.join(writes)}: {format_bytes(sum(writes.values()))})"
