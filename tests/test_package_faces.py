"""The package faces of materialise/ and splits/ export the names they
exported before the split into single-concept modules (the 0.1 lists,
written down here), and each name is defined in one module only."""
from __future__ import annotations

import importlib

import pytest

#: ``d3dfacs.materialise.__all__`` at 0.1.
MATERIALISE_01 = ["FORMATS", "MaterialiseReport", "MissingStepsError", "Stage",
                  "catalog_fingerprint", "holds_raw", "lineage", "materialise", "parent_of",
                  "parse_stage", "read_manifest", "write_npz_streaming"]
#: The names ``d3dfacs.splits`` defined at 0.1 (splits/make.py, read.py, dataset.py).
SPLITS_01 = ["DEFAULT_MIN_COUNT", "DEFAULT_APEX_HALF_WIDTH", "NEUTRAL_FRACTION",
             "LABEL_ROW_GROUP", "AD_KINDS", "EYE_HEAD_KINDS", "NEVER_LABELS", "FILES", "Protocol",
             "parse_protocol", "FrameRule", "parse_frames", "parse_aus", "read_fixed",
             "store_fingerprint", "select_label_codes", "make_labels", "subject_counts",
             "fold_cost", "greedy_folds", "round_robin_folds", "holdout_folds", "assign_folds",
             "check_learnable", "SplitResult", "make_splits", "write_splits", "FORMAT",
             "FORMAT_VERSION", "read_meta", "check_splits", "load_labelled", "LabelledFolder",
             "open_labelled", "load", "iter_batches", "SplitDataset", "open",
             "FeatureSource", "parse_feature_source"]


@pytest.mark.parametrize("package, names", [("d3dfacs.materialise", MATERIALISE_01),
                                            ("d3dfacs.splits", SPLITS_01)])
def test_the_face_keeps_its_names(package, names):
    face = importlib.import_module(package)
    missing = [n for n in names if not hasattr(face, n)]
    assert not missing, f"{package} lost {missing}"
    assert set(names) <= set(face.__all__)


def test_functions_are_not_shadowed_by_modules():
    import d3dfacs.materialise as m
    import d3dfacs.splits as s
    assert callable(m.materialise) and callable(s.open) and callable(s.make_splits)


def test_the_old_fingerprint_names_are_the_one_fingerprint():
    from d3dfacs.materialise import catalog_fingerprint
    from d3dfacs.splits import store_fingerprint
    from d3dfacs.store.fingerprint import catalogue_fingerprint
    assert catalog_fingerprint is store_fingerprint is catalogue_fingerprint
