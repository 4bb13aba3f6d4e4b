"""Stages: what a materialised subset holds, from ``raw`` to ``meshes:<method>``.

A stage names a point of the pipeline (``raw``, ``rasterised``,
``registered:<method>``, ``meshes:<method>``) and so which catalogue steps
must be done and which arrays are copied. Its own module because selection,
computing and both writers all ask the stage and nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ParameterError
from ..names import (DEFAULT_METHOD, RAW as RAW_STEP, STEP2_METHODS as METHODS, meshes_step,
                     procrustes_step)


@dataclass(frozen=True)
class Stage:
    """What a stage copies.

    Attributes
    ----------
    text : str
        As given (``"meshes:aam_tps"``).
    kind : {"raw", "rasterised", "registered", "meshes"}
    method : str or None
        The registration method of ``registered``/``meshes``.
    raw : bool
        Whether the raw arrays (textures, ragged meshes) are included.
    steps : tuple of str
        ``derived`` steps whose outputs must exist for every sequence.
    optional_steps : tuple of str
        Steps included where present (``procrustes_<method>``).
    """

    text: str
    kind: str
    method: str | None
    raw: bool
    steps: tuple[str, ...]
    optional_steps: tuple[str, ...] = ()

    @property
    def mesh_steps(self) -> tuple[str, ...]:
        """Steps whose outputs are written as OBJ/PLY meshes."""
        return (RAW_STEP,) if self.kind == "raw" else self.steps + self.optional_steps


def parse_stage(text: str) -> Stage:
    """``raw``, ``rasterised``, ``registered:<method>`` or ``meshes:<method>``.

    Raises
    ------
    ParameterError
        For another stage name or an unknown method.
    """
    kind, _, method = str(text).strip().partition(":")
    if kind in ("raw", "rasterised") and not method:
        return Stage(text, kind, None, True, () if kind == "raw" else ("rasterise",))
    if kind in ("registered", "meshes"):
        if method not in METHODS:
            raise ParameterError(f"stage {text!r}: unknown method {method!r}; choose from "
                                 f"{', '.join(METHODS)} (e.g. {kind}:{DEFAULT_METHOD})")
        if kind == "registered":
            return Stage(text, kind, method, True, ("rasterise", method))
        return Stage(text, kind, method, False, (meshes_step(method),),
                     (procrustes_step(method),))
    raise ParameterError(f"stage {text!r}: expected raw, rasterised, registered:<method> "
                         f"or meshes:<method> (methods {', '.join(METHODS)})")


__all__ = ["Stage", "parse_stage"]
