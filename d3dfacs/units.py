"""CF-style units for every array in the store.

Arrays carry a ``units`` attribute in the spelling of the CF conventions
(UDUNITS strings: ``mm``, ``s``, ``1`` for dimensionless numbers, counts,
flags and 8-bit colour levels), with the one project unit ``px`` (a pixel
of the UV map, ``schemas/conventions.md``), which UDUNITS does not define.
Where a writer declared its units in free text (``"grey level in [0, 1]"``)
the text is kept as ``description``, so nothing said about an array is lost.

:func:`cf_attrs` is applied by writers (``Store.put_arrays`` /
``create_array`` and the transforms' output sink) and by readers
(:mod:`d3dfacs.access`) for stores written before it existed.
"""
from __future__ import annotations

from typing import Any, Mapping

#: Free-text units writers declared -> CF spelling. Anything else that is not
#: already a CF string below is kept as ``description`` and becomes ``1``.
_FREE_TEXT = {
    "pixels": "1",            # counts of pixels (folds)
    "faces": "1",             # counts of faces
    "fraction of pixels": "1",
    "grey level in [0, 1]": "1",
    "sRGB 8-bit": "1",
    # A 4x4 pose mixes a dimensionless rotation with a translation in mm: no
    # one unit fits, so "1", and the description says which entries are mm.
    "mm (translation)": "1",
}
CF_UNITS = frozenset({"mm", "mm2", "m", "s", "1", "px", "px s-1", "mm s-1"})


def cf_units(declared: Any) -> tuple[str, str | None]:
    """``(units, description)`` for a declared unit string (or ``None``).

    Parameters
    ----------
    declared : str or None
        What the writer said; ``None`` or ``""`` means dimensionless.

    Returns
    -------
    units : str
        A CF/UDUNITS spelling, or ``px``.
    description : str or None
        The declared text where it said more than the unit.
    """
    text = "" if declared is None else str(declared).strip()
    if text in CF_UNITS:
        return text, None
    if not text:
        return "1", None
    return _FREE_TEXT.get(text, "1"), text


def cf_attrs(attrs: Mapping[str, Any] | None) -> dict[str, Any]:
    """``attrs`` with ``units`` in CF spelling (and ``description`` kept)."""
    out = dict(attrs or {})
    units, description = cf_units(out.get("units"))
    out["units"] = units
    if description is not None:
        out.setdefault("description", description)
    return out
