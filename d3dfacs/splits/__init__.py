"""AU-recognition splits: make them (:func:`make_splits`), read them
(:func:`open`, :func:`load`, :func:`iter_batches`), their features and the
baseline classifier (:mod:`d3dfacs.splits.baseline`).

One module per concept: :mod:`.protocol`, :mod:`.frames` (frame rules),
:mod:`.labels`, :mod:`.folds`, :mod:`.features`, :mod:`.write` and
:mod:`.readme` (the folder), :mod:`.make` (the entry point), :mod:`.read`
and :mod:`.dataset` (reading it back), :mod:`.baseline`.
"""
from ..store.fingerprint import catalogue_fingerprint as store_fingerprint  # its 0.1 name
from .dataset import SplitDataset, open
from .features import FeatureSource, parse_feature_source
from .folds import (assign_folds, check_learnable, fold_cost, greedy_folds, holdout_folds,
                    round_robin_folds, subject_counts)
from .frames import DEFAULT_APEX_HALF_WIDTH, NEUTRAL_FRACTION, FrameRule, parse_frames
from .labels import (AD_KINDS, DEFAULT_MIN_COUNT, EYE_HEAD_KINDS, NEVER_LABELS, make_labels,
                     parse_aus, select_label_codes)
from .make import make_splits
from .protocol import Protocol, parse_protocol, read_fixed
from .read import (FORMAT, FORMAT_VERSION, LabelledFolder, check_splits, iter_batches, load,
                   load_labelled, open_labelled, read_meta)
from .write import FILES, LABEL_ROW_GROUP, SplitResult, write_splits


__all__ = ["AD_KINDS", "DEFAULT_APEX_HALF_WIDTH", "DEFAULT_MIN_COUNT", "EYE_HEAD_KINDS", "FILES",
           "FORMAT", "FORMAT_VERSION", "FeatureSource", "FrameRule", "LABEL_ROW_GROUP",
           "LabelledFolder", "NEUTRAL_FRACTION", "NEVER_LABELS", "Protocol", "SplitDataset",
           "SplitResult", "assign_folds", "check_learnable", "check_splits", "fold_cost",
           "greedy_folds", "holdout_folds", "iter_batches", "load", "load_labelled",
           "make_labels", "make_splits", "open", "open_labelled", "parse_aus",
           "parse_feature_source", "parse_frames", "parse_protocol", "read_fixed", "read_meta",
           "round_robin_folds", "select_label_codes", "store_fingerprint", "subject_counts",
           "write_splits"]
