"""Quantitative evaluation of the registration pipeline (the paper's Section 5).

- :mod:`.tracking`: landmark error per frame, Table 2 beside the paper's;
- :mod:`.dense`: dense correspondence error against the synthetic corpus'
  ground-truth canonical surface (what the paper could not measure);
- :mod:`.model_quality`: compactness, generalisation, specificity;
- :mod:`.figures`: Figures 3 and 4 and the curves;
- :mod:`.report`: headline table, CSV/Parquet tables, ``report.md``;
- :func:`evaluate`: all of it (``d3dfacs evaluate``).

Definitions: ``schemas/evaluation.md``.
"""
from .dense import (ErrorHistogram, canonical_image, dense_error_map, error_stats,
                    sample_canonical, sequence_dense_errors)
from .evaluate import EvaluationResult, compute_missing, evaluate
from .model_quality import holdout_folds, model_quality, specificity
from .sources import METHODS
from .tracking import landmark_errors_px, paper_scale, paper_table2, table2

__all__ = ["METHODS", "ErrorHistogram", "EvaluationResult", "canonical_image",
           "compute_missing", "dense_error_map", "error_stats", "evaluate", "holdout_folds",
           "landmark_errors_px", "model_quality", "paper_scale", "paper_table2",
           "sample_canonical", "sequence_dense_errors", "specificity", "table2"]
