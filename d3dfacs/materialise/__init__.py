"""Materialise: a registered subset of a store as a new store or plain mesh files.

One module per concept: :mod:`.stages` (what a stage holds), :mod:`.select`
(selection and readiness), :mod:`.compute` (running what is missing),
:mod:`.plan` (what to copy), :mod:`.source` (reading arrays safely),
:mod:`.to_store` and :mod:`.to_files` (the two writers, :mod:`.npz` and
:mod:`.mesh_export` for file formats), :mod:`.lineage` (the parent link) and
:mod:`.subset` (the entry point, :func:`materialise`).
"""
from ..store.fingerprint import catalogue_fingerprint as catalog_fingerprint  # its 0.1 name
# parent_of and holds_raw are re-exported: the subset record is part of this API.
from ..store.subset import holds_raw, parent_of
from .lineage import lineage
from .npz import write_npz_streaming
from .select import MissingStepsError
from .stages import Stage, parse_stage
from .subset import FORMATS, MaterialiseReport, materialise
from .to_files import read_manifest


__all__ = ["FORMATS", "MaterialiseReport", "MissingStepsError", "Stage", "catalog_fingerprint",
           "holds_raw", "lineage", "materialise", "parent_of", "parse_stage", "read_manifest",
           "write_npz_streaming"]
