"""A splits folder's fold as a map-style Dataset (``len`` and ``[i]``).

``d3dfacs.splits.open(DIR, fold=k, part="train")`` returns a
:class:`SplitDataset`: ``ds[i]`` is ``(x, y)`` with ``x`` the row's features
(float32 NumPy; a vector, or a frame's mesh/texture for reference
features) and ``y`` the ``(n_aus,)`` int8 multi-hot label in the order of
``ds.label_columns``. That is the protocol of ``torch.utils.data.Dataset``,
so a PyTorch ``DataLoader`` batches it as it is (its default collate turns
NumPy arrays into tensors); d3dfacs does not import torch.
``to_hf_dataset()`` makes a Hugging Face ``datasets.Dataset`` (extra
``d3dfacs[hf]``).
"""
from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .read import _fold_subjects, open_labelled


class SplitDataset:
    """One fold's train or test rows of a folder written by ``d3dfacs splits``.

    Attributes
    ----------
    rows : pandas.DataFrame
        The rows of ``labels.parquet`` in this part, in file order (original
        row numbers as index): ``sequence_id``, ``subject``, ``frame``, ...
    label_columns : list of str
        ``au_<code>`` columns, the order of ``y``.
    labels : (n, n_aus) int8
    """

    def __init__(self, directory, fold: int = 0, part: str = "train", *, store=None):
        if part not in ("train", "test"):
            raise ParameterError(f"part must be 'train' or 'test', not {part!r}")
        folder = open_labelled(directory, store=store)
        subjects = _fold_subjects(folder.splits, folder.directory, int(fold), part)
        self.directory, self.fold, self.part = folder.directory, int(fold), part
        self.meta = folder.meta
        self.rows = folder.labels[folder.labels["subject"].isin(subjects)]
        self.label_columns = list(folder.meta["label_columns"])
        self.labels = self.rows[self.label_columns].to_numpy(np.int8)
        self._features = folder.features
        self._index = self.rows.index.to_numpy()

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i):
        """``(x, y)`` of row ``i`` (negative counts from the end)."""
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"SplitDataset indices are integers, not {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"index {i} out of range for {n} rows")
        i = int(i) % n
        x = self._features.rows(self._index[i:i + 1])[0]
        return np.asarray(x, dtype=np.float32), self.labels[i]

    def __repr__(self) -> str:
        return (f"SplitDataset({str(self.directory)!r}, fold={self.fold}, part={self.part!r}, "
                f"rows={len(self)}, labels={self.label_columns})")

    def to_hf_dataset(self):
        """The rows as a Hugging Face ``datasets.Dataset``: columns ``x``, ``y``
        and the label table's ``sequence_id``, ``subject``, ``frame``.

        Needs the optional extra: ``pip install 'd3dfacs[hf]'``.
        """
        try:
            import datasets
        except ImportError:
            raise ParameterError("to_hf_dataset needs the Hugging Face 'datasets' package: "
                                 "pip install 'd3dfacs[hf]'") from None
        x = self._features.rows(self._index).astype(np.float32)
        columns = {"x": list(x), "y": list(self.labels)}
        for name in ("sequence_id", "subject", "frame"):
            if name in self.rows:
                columns[name] = self.rows[name].tolist()
        return datasets.Dataset.from_dict(columns)


def open(directory, fold: int = 0, part: str = "train", *, store=None):  # noqa: A001
    """One fold's ``part`` (``"train"``/``"test"``) as a Dataset with ``len``
    and ``[i] -> (x, y)``; see :class:`d3dfacs.splits.dataset.SplitDataset`."""
    return SplitDataset(directory, fold, part, store=store)
