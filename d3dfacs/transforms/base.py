"""What a transform is: a name, a version, typed parameters, inputs, outputs.

A transform turns one sequence's input arrays into derived arrays. It is a
pure function of its inputs and parameters, so its outputs carry a
fingerprint: a hash of the transform's name, version and parameters and of
the fingerprints of its inputs (Lance / HF ``datasets`` style). The runner
(:mod:`d3dfacs.transforms.runner`) uses fingerprints to skip work that is
up to date and to tell stale outputs from current ones.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from ..errors import ParameterError
from ..names import AGGREGATE_ID, RAW as RAW_STEP  # noqa: F401 (re-exported)


@dataclass(frozen=True)
class Param:
    """A typed transform parameter.

    Parameters
    ----------
    name : str
    type : type
        ``int``, ``float``, ``str`` or ``bool``; CLI strings are converted.
    default : object
    help : str
    choices : tuple, optional
        Allowed values.
    minimum, maximum : float, optional
        Inclusive bounds for numbers.
    check : callable, optional
        ``check(value, field) -> value``, raising :class:`ParameterError`
        (e.g. :func:`d3dfacs.names.check_name` for names that reach the catalogue).
    """

    name: str
    type: type
    default: Any
    help: str = ""
    choices: tuple | None = None
    minimum: float | None = None
    maximum: float | None = None
    check: Callable[[Any, str], Any] | None = None

    def convert(self, value: Any) -> Any:
        """Coerce and validate ``value``, raising :class:`ParameterError`."""
        try:
            value = _coerce(self.type, value)
        except (TypeError, ValueError):
            raise ParameterError(
                f"parameter {self.name!r}: {value!r} is not a valid {self.type.__name__}"
            ) from None
        if self.choices is not None and value not in self.choices:
            raise ParameterError(
                f"parameter {self.name!r}: {value!r} is not one of {list(self.choices)}")
        if self.minimum is not None and value < self.minimum:
            raise ParameterError(f"parameter {self.name!r}: {value} < minimum {self.minimum}")
        if self.maximum is not None and value > self.maximum:
            raise ParameterError(f"parameter {self.name!r}: {value} > maximum {self.maximum}")
        if self.check is not None:
            value = self.check(value, f"parameter {self.name!r}")
        return value


def _coerce(kind: type, value: Any) -> Any:
    if kind is bool and isinstance(value, str):
        lowered = value.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(value)
    if kind is int and isinstance(value, float) and not value.is_integer():
        raise ValueError(value)
    if kind in (int, float) and isinstance(value, bool):
        raise ValueError(value)
    return kind(value)


def whole_array_chunks(shape, params) -> dict:
    """``array_kwargs`` for a small array stored as one chunk."""
    return {"chunks": tuple(shape)}


def one_frame_chunks(shape, params) -> dict:
    """``array_kwargs`` for per-frame images: one chunk per frame."""
    return {"chunks": (1,) + tuple(shape[1:])}


#: Frames per chunk of per-frame mesh arrays; writers fill whole blocks of
#: this many frames, since writing one frame re-encodes its whole chunk.
FRAME_BLOCK = 64


def frame_block_chunks(shape, params) -> dict:
    """``array_kwargs`` for per-frame meshes: blocks of up to :data:`FRAME_BLOCK` frames."""
    return {"chunks": (min(FRAME_BLOCK, shape[0]),) + tuple(shape[1:])}


def frame_blocks(n_frames: int):
    """``slice`` objects covering ``range(n_frames)`` chunk by chunk."""
    return [slice(start, min(start + FRAME_BLOCK, n_frames))
            for start in range(0, n_frames, FRAME_BLOCK)]


@dataclass(frozen=True)
class OutputSpec:
    """A derived array a transform writes for each sequence.

    ``array_kwargs`` is called with the array's shape and the parameters and
    returns extra ``zarr.create_array`` keyword arguments (chunks, codecs).
    """

    name: str
    dtype: str
    dimension_names: tuple[str, ...]
    units: str = ""
    array_kwargs: Callable[[tuple[int, ...], Mapping[str, Any]], dict] | None = None


@dataclass(frozen=True)
class Transform:
    """A catalogue-level transform: computes per sequence, writes derived arrays.

    Subclasses set the class attributes and implement :meth:`compute`.
    """

    name: str = ""
    version: str = "1"
    description: str = ""
    params: tuple[Param, ...] = ()
    reads: tuple[str, ...] = (RAW_STEP,)
    writes: tuple[OutputSpec, ...] = ()
    #: Arrays a task may also write (a registration's renderings, with
    #: ``cache_views``); the runner does not require them.
    optional_writes: tuple[OutputSpec, ...] = ()
    examples: str = ""
    extra: dict = field(default_factory=dict)

    def resolve_params(self, given: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Defaults overlaid with ``given``, each validated; unknown names raise."""
        given = dict(given or {})
        known = {p.name: p for p in self.params}
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ParameterError(
                f"{self.name}: unknown parameter(s) {unknown}; known: {sorted(known)}")
        return {name: p.convert(given.get(name, p.default)) for name, p in known.items()}

    def bind_params(self, store, params: Mapping[str, Any]) -> dict[str, Any]:
        """Parameters with store-dependent defaults made explicit, before
        fingerprinting (``register_global`` fills in its template), so an
        output records exactly what it was computed from."""
        return dict(params)

    def step_name(self, params: Mapping[str, Any]) -> str:
        """The ``derived.step`` its outputs are catalogued under.

        The transform's name, unless several outputs of it must coexist per
        sequence (``build_model`` names the step after the model).
        """
        return self.name

    def input_steps(self, params: Mapping[str, Any]) -> tuple[str, ...]:
        """The steps whose outputs for the same sequence this transform reads.

        Static (``reads``) unless a subclass makes it depend on parameters,
        as ``register_global`` does with its ``method``.
        """
        return self.reads

    def extra_inputs(self, store, sequence: Mapping[str, Any], params: Mapping[str, Any],
                     derived) -> dict[str, tuple[str, str]]:
        """Inputs from other sequences: ``{label: (array_prefix, fingerprint)}``.

        Their fingerprints enter this output's fingerprint, so a change there
        makes it stale. Raise :class:`ParameterError` when one is missing.
        """
        return {}

    def output(self, name: str) -> OutputSpec:
        for spec in self.writes + self.optional_writes:
            if spec.name == name:
                return spec
        raise KeyError(f"{self.name} writes no array {name!r}")

    def compute(self, inputs, outputs, params: Mapping[str, Any]) -> dict:
        """Compute one sequence.

        Parameters
        ----------
        inputs : d3dfacs.transforms.execute.SequenceInputs
            Read access to this sequence's input arrays and catalogue rows.
        outputs : d3dfacs.transforms.sink.OutputSink
            Creates this transform's output arrays (``outputs.create(name,
            shape)``), to be filled frame by frame.
        params : dict
            Validated parameters.

        Returns
        -------
        dict
            Summary figures for the catalogue (JSON-serialisable), e.g.
            frames processed and quality measures.
        """
        raise NotImplementedError


def fingerprint(name: str, version: str, params: Mapping[str, Any],
                input_fingerprints: Mapping[str, str]) -> str:
    """SHA-256 over a transform's identity, parameters and input fingerprints."""
    payload = json.dumps({"transform": name, "version": version,
                          "params": dict(sorted(params.items())),
                          "inputs": dict(sorted(input_fingerprints.items()))},
                         sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()



@dataclass(frozen=True)
class AggregateTransform(Transform):
    """A transform over the whole selection at once (Procrustes, PCA models).

    It writes per-sequence outputs, like any transform, plus one group of
    outputs for the selection (a mean shape, a model) catalogued as the
    ``derived`` row with ``sequence_id == "*"``. Its fingerprint covers every
    selected sequence's inputs, so a change in any makes all of it stale.
    It runs in the coordinator process, streaming from the store.
    """

    def compute_all(self, store, inputs: list, outputs: list, aggregate_group,
                    params: Mapping[str, Any], progress: bool = False
                    ) -> tuple[list[dict], dict]:
        """Compute the selection.

        Parameters
        ----------
        inputs, outputs : lists of SequenceInputs and OutputSink, one per sequence
        aggregate_group : zarr.Group
            Where the selection-wide outputs go.
        progress : bool
            Draw progress bars (:func:`d3dfacs.runtime.progress.progress_bar`):
            a selection-wide step is one task, and minutes long on a corpus.

        Returns
        -------
        (per-sequence summaries, selection summary)
        """
        raise NotImplementedError
