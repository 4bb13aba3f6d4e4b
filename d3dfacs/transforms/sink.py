"""Where a task writes: its output arrays, under the fingerprinted prefix.

One task writes one sequence's arrays, whole, under a prefix named by the
output fingerprint, so parallel tasks never share a chunk or shard; the
prefix is marked complete only when every declared output is written.
"""
from __future__ import annotations

import numpy as np

from .. import __version__
from ..geometry.image3d import fixed_point_view
from ..store.codecs import with_checksum
from ..units import cf_attrs
from .base import Transform, one_frame_chunks, whole_array_chunks
from .plan import TaskSpec


def _derived_compressor():
    """Blosc-LZ4 with byte shuffle: derived arrays are rewritten whenever a
    parameter changes, so write speed matters more than the last 20% of size
    (the raw arrays use zstd; see schemas/store.md)."""
    from zarr.codecs import BloscCodec
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]


class OutputSink:
    """Creates a task's output arrays under its fingerprinted prefix.

    The prefix group is begun (erasing any unfinished earlier attempt there)
    on the first array and marked complete by :meth:`finish`.
    """

    def __init__(self, store, transform: Transform, spec: TaskSpec):
        self._store = store
        self._transform = transform
        self._spec = spec
        self._group = None
        self.created: list[str] = []
        #: name -> decoded bytes of each array created (for the INFO log).
        self.written: dict[str, int] = {}

    def _begin(self):
        if self._group is None:
            self._group = self._store.begin_prefix(self._spec.output_prefix, {
                "step": self._transform.name, "sequence_id": self._spec.sequence_id,
                "fingerprint": self._spec.fingerprint, "params": self._spec.params,
                "code_version": __version__})
        return self._group

    def create(self, name: str, shape: tuple[int, ...], **overrides):
        """An empty output array ``name`` of ``shape``, with the declared dtype,
        dimension names and chunking, to be filled by the caller."""
        out = self._transform.output(name)
        kwargs = (one_frame_chunks if len(shape) > 1 else whole_array_chunks)(shape, self._spec.params)
        if out.array_kwargs is not None:
            kwargs.update(out.array_kwargs(tuple(shape), self._spec.params))
        kwargs.update(overrides)
        kwargs.setdefault("dimension_names", out.dimension_names)
        kwargs.setdefault("fill_value", 0)
        # Every stored chunk carries a CRC-32C (d3dfacs.store.codecs).
        kwargs["compressors"] = with_checksum(kwargs.get("compressors", _derived_compressor()))
        kwargs.setdefault("dtype", out.dtype)  # a fixed-point encoding stores int16
        # Written with the array's metadata (one zarr.json write, not two).
        kwargs["attributes"] = {**kwargs.get("attributes", {}), "step": self._transform.name,
                                **cf_attrs({"units": out.units}),
                                "sequence_id": self._spec.sequence_id,
                                "fingerprint": self._spec.fingerprint}
        array = self._begin().create_array(name, shape=tuple(int(s) for s in shape),
                                           overwrite=True, **kwargs)
        self.created.append(name)
        self.written[name] = int(np.prod(array.shape, dtype=np.int64)) * array.dtype.itemsize
        return fixed_point_view(array)

    def finish(self) -> None:
        self._store.finish_prefix(self._begin())
