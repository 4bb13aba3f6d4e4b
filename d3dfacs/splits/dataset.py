"""A splits folder's fold as a map-style Dataset (``len`` and ``[i]``).

``d3dfacs.splits.open(DIR, fold=k, split="train")`` returns a
:class:`SplitDataset`: ``ds[i]`` is ``(x, y)`` with ``x`` the row's features
(float32 NumPy; a vector, or a frame's mesh/texture for reference
features) and ``y`` the ``(n_aus,)`` float32 multi-hot label (0.0 or 1.0)
in the order of ``ds.label_columns``. That is the protocol of
``torch.utils.data.Dataset``, so a PyTorch ``DataLoader`` batches it as it
is (its default collate turns NumPy arrays into tensors) and the label
batch is the float32 target ``torch.nn.BCEWithLogitsLoss`` takes (an int8
target makes it fail); d3dfacs does not import torch.
``to_hf_dataset()`` makes a Hugging Face ``datasets.Dataset`` (extra
``d3dfacs[hf]``) that keeps the label names, weights, phases and intensities.

The side of a fold is ``split=`` here as in :func:`~.read.iter_batches` (and
as the ``split`` column of ``splits.parquet``); the 0.1 spelling ``part=``
still works for one release, with a :class:`DeprecationWarning`.
"""
from __future__ import annotations

import json
import warnings

import numpy as np

from ..errors import ParameterError
from .read import _fold_subjects, check_split, open_labelled

#: Label-table columns an HF dataset keeps beside ``x`` and ``y``, when present.
HF_ROW_COLUMNS = ("sequence_id", "subject", "frame", "frame_index", "phase", "weight")


def deprecated_part(split: str | None, part: str | None, where: str) -> str:
    """``split``, or the 0.1 keyword ``part`` with a :class:`DeprecationWarning`."""
    if part is None:
        return "train" if split is None else split
    if split is not None:
        raise ParameterError(f"{where}: give split= only (part= is its old name)")
    warnings.warn(f"{where}: part= is renamed split= (as in iter_batches); part= goes in the "
                  "next release", DeprecationWarning, stacklevel=3)
    return part


class SplitDataset:
    """One fold's train or test rows of a folder written by ``d3dfacs splits``.

    Attributes
    ----------
    rows : pandas.DataFrame
        The rows of ``labels.parquet`` on this side, in file order (original
        row numbers as index): ``sequence_id``, ``subject``, ``frame``,
        ``phase``, ``weight``, ``int_<n>``, ...
    label_columns : list of str
        ``au_<code>`` columns, the order of ``y``.
    intensity_columns : list of str
        ``int_<code>`` columns (0-5), in the same code order.
    labels : (n, n_aus) float32
        Multi-hot 0.0/1.0: the target a BCE loss takes as it is.
    split : {"train", "test"}
    """

    def __init__(self, directory, fold: int = 0, split: str | None = None, *, store=None,
                 part: str | None = None):
        split = check_split(deprecated_part(split, part, "SplitDataset"))
        folder = open_labelled(directory, store=store)
        subjects = _fold_subjects(folder.splits, folder.directory, int(fold), split)
        self.directory, self.fold, self.split = folder.directory, int(fold), split
        self.meta = folder.meta
        self.rows = folder.labels[folder.labels["subject"].isin(subjects)]
        self.label_columns = list(folder.meta["label_columns"])
        self.intensity_columns = [c for c in folder.meta.get("intensity_columns", [])
                                  if c in self.rows]
        self.labels = self.rows[self.label_columns].to_numpy(np.float32)
        self._features = folder.features
        self._index = self.rows.index.to_numpy()

    @property
    def part(self) -> str:
        """The 0.1 name of :attr:`split`."""
        warnings.warn("SplitDataset.part is renamed .split", DeprecationWarning, stacklevel=2)
        return self.split

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i):
        """``(x, y)`` of row ``i`` (negative counts from the end): float32 both."""
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"SplitDataset indices are integers, not {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"index {i} out of range for {n} rows")
        i = int(i) % n
        x = self._features.rows(self._index[i:i + 1])[0]
        return np.asarray(x, dtype=np.float32), self.labels[i]

    def __repr__(self) -> str:
        return (f"SplitDataset({str(self.directory)!r}, fold={self.fold}, split={self.split!r}, "
                f"rows={len(self)}, labels={self.label_columns})")

    def hf_columns(self) -> tuple[dict, dict]:
        """What :meth:`to_hf_dataset` gives ``datasets``: ``(columns, metadata)``.

        ``columns`` maps a column name to one value per row: ``x`` (float32
        features), ``y`` (float32 multi-hot, ``label_columns`` order), the
        label table's :data:`HF_ROW_COLUMNS` (``phase``, the per-row
        ``weight``, ...) and every ``int_<n>`` intensity column (0-5).
        ``metadata`` names the labels, the intensities, the fold and the side,
        written as the HF dataset's ``info.description`` (JSON), since a list
        feature cannot carry names of its own.
        """
        x = np.asarray(self._features.rows(self._index), dtype=np.float32)
        columns = {"x": list(x), "y": list(self.labels)}
        for name in (*HF_ROW_COLUMNS, *self.intensity_columns):
            if name in self.rows:
                columns[name] = self.rows[name].tolist()
        metadata = {"label_columns": self.label_columns,
                    "label_names": [f"AU{c.split('_', 1)[1]}" for c in self.label_columns],
                    "intensity_columns": self.intensity_columns,
                    "fold": self.fold, "split": self.split,
                    "splits_folder": str(self.directory)}
        return columns, metadata

    def to_hf_dataset(self):
        """The rows as a Hugging Face ``datasets.Dataset`` (see :meth:`hf_columns`):
        ``x``, ``y``, ``phase``, ``weight``, ``int_<n>`` and the row identifiers
        as columns; the label names in ``info.description`` (JSON); the side
        as its ``split``.

        Needs the optional extra: ``pip install 'd3dfacs[hf]'``.
        """
        try:
            import datasets
        except ImportError:
            raise ParameterError("to_hf_dataset needs the Hugging Face 'datasets' package: "
                                 "pip install 'd3dfacs[hf]'") from None
        columns, metadata = self.hf_columns()
        info = datasets.DatasetInfo(description=json.dumps(metadata))
        return datasets.Dataset.from_dict(columns, info=info, split=self.split)


def open(directory, fold: int = 0, split: str | None = None, *, store=None,  # noqa: A001
         part: str | None = None):
    """One fold's ``split`` (``"train"``, the default, or ``"test"``) as a
    Dataset with ``len`` and ``[i] -> (x, y)``; see
    :class:`d3dfacs.splits.dataset.SplitDataset`. ``part=`` is the deprecated
    0.1 name of ``split=``."""
    return SplitDataset(directory, fold, deprecated_part(split, part, "d3dfacs.splits.open"),
                        store=store)
