"""The one registry of names: Step-2 methods, pipeline steps, the steps their
outputs are catalogued under, stage names and status values.

Every other module imports these; nothing else spells them. It sits at the
bottom of the house (it imports only :mod:`d3dfacs.errors`), so io, store,
transforms, exports and cli can all use it.

Catalogue spellings (``derived.step``) and stage names (the Store API,
``materialise --stage``, the viewer) are two views of one thing::

    derived.step      stage
    rasterise         rasterise
    aam_tps           aam_tps
    global_aam_tps    global:aam_tps
    meshes_aam_tps    meshes:aam_tps
    procrustes_lk     procrustes:lk
    model_default     model:default
"""
from __future__ import annotations

from typing import Iterable

from .errors import ParameterError

# -- Step 2: the per-sequence registration methods --------------------------------
#: In the pipeline's order: the paper's LK baseline, LK+TPS, the paper's AAM-TPS,
#: then ours (AAM + residual flow, AAM-constrained dense flow).
STEP2_METHODS: tuple[str, ...] = ("lk", "lk_tps", "aam_tps", "aam_flow", "aam_dense")

#: The paper's own two (its Figure 3 compares them): AAM-TPS and the LK baseline.
PAPER_METHODS: tuple[str, ...] = ("aam_tps", "lk")

#: Display names in tables and figures.
METHOD_LABELS: dict[str, str] = {"lk": "LK", "lk_tps": "LK+TPS", "aam_tps": "AAM-TPS",
                                 "aam_flow": "AAM+flow", "aam_dense": "AAM+dense"}

#: Steps 3-6's default Step-2 method: the one the registration benchmark
#: (``benchmarks/bench_registration_methods.py``) measures lowest on dense
#: error on every Table-2 row of the synthetic ``table2`` corpus at ``paper``
#: difficulty; the regime, seeds and CIs are in ``docs/registration.md``
#: (figures from ``docs/results/``). ``d3dfacs evaluate`` prints the ranking
#: measured on a given store.
DEFAULT_METHOD = "aam_dense"

# -- the pipeline's steps ---------------------------------------------------------
RAW = "raw"
RASTERISE = "rasterise"
REGISTER_GLOBAL = "register_global"
SAMPLE_MESHES = "sample_meshes"
PROCRUSTES = "procrustes"
BUILD_MODEL = "build_model"

#: The paper's six steps, with every Step-2 method, in order.
PIPELINE: tuple[str, ...] = (RASTERISE, *STEP2_METHODS, REGISTER_GLOBAL, SAMPLE_MESHES,
                             PROCRUSTES, BUILD_MODEL)

#: Steps 3-6 each catalogue their outputs under ``<kind>_<method or model name>``.
OUTPUT_KINDS: dict[str, str] = {REGISTER_GLOBAL: "global", SAMPLE_MESHES: "meshes",
                                PROCRUSTES: "procrustes", BUILD_MODEL: "model"}
NAMED_KINDS: tuple[str, ...] = tuple(OUTPUT_KINDS.values())


def global_step(method: str) -> str:
    """``derived.step`` of Step 3 for ``method``: ``global_aam_tps``."""
    return f"global_{method}"


def meshes_step(method: str) -> str:
    """``derived.step`` of Step 4 for ``method``: ``meshes_aam_tps``."""
    return f"meshes_{method}"


def procrustes_step(method: str) -> str:
    """``derived.step`` of Step 5 for ``method``: ``procrustes_aam_tps``."""
    return f"procrustes_{method}"


MODEL_PREFIX = "model_"
#: The ``sequence_id`` of a catalogue row that covers the whole selection
#: (Procrustes' mean shape, a model), not one sequence.
AGGREGATE_ID = "*"
#: The model Step 6 builds by default (``build_model``'s ``name``).
DEFAULT_MODEL = "default"
#: The demo's AU-feature model: the same meshes' shape PCA with a fixed
#: number of components (``d3dfacs.demo.AU_MODEL_COMPONENTS``), so that the
#: baseline's training folds choose how many carry the expression.
AU_MODEL = "au"


def model_step(name: str) -> str:
    """``derived.step`` of Step 6 for the model ``name``: ``model_default``.

    Raises
    ------
    ParameterError
        ``name`` is not a plain name (:func:`check_name`).
    """
    return f"{MODEL_PREFIX}{check_name(name, 'model name')}"


def stage_name(step: str) -> str:
    """The stage name of a ``derived.step``: ``global_lk`` -> ``global:lk``."""
    kind, sep, rest = step.partition("_")
    return f"{kind}:{rest}" if sep and kind in NAMED_KINDS else step


def step_of(stage: str) -> str:
    """The ``derived.step`` of a stage name: ``global:lk`` -> ``global_lk``."""
    kind, sep, rest = stage.partition(":")
    return f"{kind}_{rest}" if sep else stage


# -- status values ----------------------------------------------------------------
#: ``derived.status`` of a catalogued step output.
DONE = "done"
FAILED = "failed"
#: A sequence whose inputs are not done (the run report; never catalogued).
BLOCKED = "blocked"
#: ``d3dfacs status`` states: a catalogued output is done or failed; it is
#: stale when its fingerprint no longer matches its inputs, missing when never run.
STALE = "stale"
MISSING = "missing"
STATES: tuple[str, ...] = (DONE, STALE, MISSING, FAILED)


# -- validation -------------------------------------------------------------------
#: A name the user chooses that becomes part of the catalogue (a model's
#: name, hence its ``derived.step`` ``model_<name>``): a letter or digit, then
#: letters, digits, ``_``, ``.`` and ``-``, at most 64 characters. Such names
#: end up in paths, Zarr keys, the ``model:<name>@...`` feature syntax and the
#: viewer's page; nothing else is ever needed there (issue 26: a model named
#: ``<img src=x onerror=...>`` ran script in the viewer).
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
NAME_RULE = "a letter or digit, then letters, digits, '_', '.' or '-' (at most 64)"
#: A ``derived.step``: a transform's name or ``<kind>_<method or name>``.
STEP_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,79}"


def check_name(name, field: str = "name") -> str:
    """``name`` if it is a plain name (:data:`NAME_PATTERN`), else a one-line
    :class:`ParameterError` naming ``field``."""
    import re
    if not isinstance(name, str) or not re.fullmatch(NAME_PATTERN, name):
        raise ParameterError(f"{field}: {name!r} is not a plain name ({NAME_RULE})")
    return name


def is_step(step) -> bool:
    """Whether ``step`` has the form of a ``derived.step`` (:data:`STEP_PATTERN`)."""
    import re
    return isinstance(step, str) and re.fullmatch(STEP_PATTERN, step) is not None


def check_method(method: str, field: str = "method") -> str:
    """``method`` if it is a Step-2 method, else a one-line error listing them."""
    if method not in STEP2_METHODS:
        raise ParameterError(f"{field}: unknown method {method!r}; choose from "
                             f"{', '.join(STEP2_METHODS)}")
    return method


def check_methods(methods: "str | Iterable[str] | None",
                  field: str = "methods") -> tuple[str, ...]:
    """A method list (``"lk,aam_tps"`` or names; ``None`` is all), validated."""
    if methods is None:
        return STEP2_METHODS
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    methods = tuple(methods)
    unknown = [m for m in methods if m not in STEP2_METHODS]
    if unknown or not methods:
        raise ParameterError(f"{field}: unknown {unknown or 'empty list'}; choose from "
                             f"{', '.join(STEP2_METHODS)}")
    return tuple(dict.fromkeys(methods))
