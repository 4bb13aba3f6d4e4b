"""The project's own error types.

Every malformed input raises a subclass of :class:`D3dfacsError` whose
message names the file (or string), the line or byte where known, and the
reason, so that a batch job can record it and go on.
"""
from __future__ import annotations


class D3dfacsError(Exception):
    """Base class of every error d3dfacs raises on purpose."""


class InputError(D3dfacsError, ValueError):
    """A malformed input file or string.

    Parameters
    ----------
    reason : str
        What is wrong, in words.
    source : str, optional
        The file path (or a short label for an in-memory input).
    line : int, optional
        1-based line number, for text formats.
    byte : int, optional
        0-based byte offset, for binary formats.
    """

    def __init__(self, reason: str, source: str | None = None,
                 line: int | None = None, byte: int | None = None):
        self.reason = reason
        self.source = None if source is None else str(source)
        self.line = line
        self.byte = byte
        super().__init__(self._format())

    def _format(self) -> str:
        where = self.source or "<input>"
        if self.line is not None:
            where += f":{self.line}"
        elif self.byte is not None:
            where += f" (byte {self.byte})"
        return f"{where}: {self.reason}"


class FacsParseError(InputError):
    """An invalid FACS code string.

    Attributes
    ----------
    text : str
        The whole string that was parsed.
    token : str
        The offending token.
    position : int
        0-based character offset of the token in ``text``.
    """

    def __init__(self, text: str, token: str, position: int, reason: str,
                 source: str | None = None, line: int | None = None):
        self.text = text
        self.token = token
        self.position = position
        detail = (f"invalid FACS string {text!r}: token {token!r} at "
                  f"position {position}: {reason}")
        super().__init__(detail, source=source, line=line)


class ParameterError(D3dfacsError, ValueError):
    """A bad parameter value, raised before any work starts."""


class SchemaError(D3dfacsError):
    """A table or array that does not match the store's schema."""


class StoreError(D3dfacsError):
    """A store that is missing, damaged, locked or inconsistent."""
