"""Step 3's feature regions of the template UV frame, and per-region means on planted maps."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from matplotlib.path import Path as PolyPath
from scipy.spatial import ConvexHull

from d3dfacs.evaluation.groundtruth_steps import (GroundTruthSteps, REGIONS, feature_regions,
                                                  region_rows)
from d3dfacs.synth.face import LANDMARK_NAMES

GROUPS = {"brows": ("brow",), "eyes": ("_eye_",),
          "nose": ("nose_", "_ala", "_nostril", "subnasale"), "mouth": ("lip", "mouth_")}


@pytest.fixture(scope="module")
def template(tiny_corpus):
    """A real template's neutral landmarks (px) and UV shape, from the synth's ground truth."""
    npz = sorted((tiny_corpus / "groundtruth").glob("*/*/*.npz"))[0]
    with np.load(npz) as data:
        landmarks = data["landmarks_px"].astype(np.float64)
    return landmarks, (128, 160)


def _strict_hull(points, shape):
    """Pixels strictly inside the landmark hull (0.5 px in), by an independent route."""
    hull = PolyPath(points[ConvexHull(points).vertices])
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    grid = np.column_stack([x.ravel(), y.ravel()])
    # matplotlib's radius shrinks or grows the polygon by its orientation: keep the smaller
    a, b = hull.contains_points(grid, radius=-0.5), hull.contains_points(grid, radius=0.5)
    inside = a if a.sum() <= b.sum() else b
    return inside.reshape(shape)


def test_regions_are_disjoint_nonempty_and_cover_the_hull(template):
    landmarks, shape = template
    regions = feature_regions(landmarks, shape)
    assert list(regions) == list(REGIONS)
    stack = np.stack(list(regions.values())).astype(int)
    assert stack.sum(axis=0).max() == 1                     # disjoint
    inside = _strict_hull(landmarks, shape)
    assert inside.sum() > 500
    assert stack.sum(axis=0)[inside].min() == 1             # cover the hull
    for name, mask in regions.items():
        assert mask.sum() > 10, name


def test_every_landmark_lies_in_its_own_features_region(template):
    landmarks, shape = template
    regions = feature_regions(landmarks, shape)
    for name, (x, y) in zip(LANDMARK_NAMES, landmarks):
        group = next(g for g, keys in GROUPS.items() if any(k in name for k in keys))
        assert regions[group][int(round(y)), int(round(x))], (name, group)


def test_cheeks_sit_between_eyes_and_mouth_and_jaw_below_the_mouth(template):
    landmarks, shape = template
    regions = feature_regions(landmarks, shape)
    rows = {name: np.nonzero(mask)[0].mean() for name, mask in regions.items()}
    down = np.sign(rows["mouth"] - rows["brows"])
    assert down * rows["eyes"] < down * rows["cheeks"] < down * rows["jaw"]
    assert down * rows["mouth"] < down * rows["jaw"]


def test_per_region_means_of_a_planted_map_are_exact(template):
    """error = region id (+ 100 outside every region): each region's mean is its id."""
    landmarks, shape = template
    regions = feature_regions(landmarks, shape)
    error = np.full(shape, 100.0)
    for k, mask in enumerate(regions.values()):
        error[mask] = k
    error[0, 0] = np.nan                                    # NaNs are not pixels
    rows = {r["region"]: r for r in region_rows(error, regions)}
    for k, name in enumerate(REGIONS):
        assert rows[name]["mean_mm"] == k
        assert rows[name]["n_pixels"] == regions[name].sum()


def _table(error_maps, parts):
    rows = []
    for sid, (relation, error) in error_maps.items():
        for part in region_rows(error, parts):
            rows.append({"sequence_id": sid, "subject": sid, "relation": relation,
                         "frame_index": 0, "is_neutral": True, **part})
    return pd.DataFrame(rows)


def test_summary_reports_per_region_means_and_keeps_the_hull_rows(template):
    landmarks, shape = template
    regions = feature_regions(landmarks, shape)
    hull = _strict_hull(landmarks, shape) | np.logical_or.reduce(list(regions.values()))
    parts = {"inside": hull, "outside": ~hull}
    maps = {}
    for sid, relation, offset in (("a", "within", 0.0), ("b", "cross", 10.0), ("c", "cross", 10.0)):
        error = np.full(shape, 50.0 + offset)
        for k, mask in enumerate(regions.values()):
            error[mask] = k + offset
        maps[sid] = (relation, error)
    full = GroundTruthSteps({"step3": _table(maps, {**parts, **regions})}).summary()
    hull_only = GroundTruthSteps({"step3": _table(maps, parts)}).summary()
    pd.testing.assert_frame_equal(full.iloc[:len(hull_only)], hull_only)
    per_region = full.iloc[len(hull_only):]
    assert len(per_region) == 2 * len(REGIONS)
    for relation in ("within", "cross"):
        named = per_region[per_region["relation"] == relation]["measure"].str.split().str[1]
        assert list(named) == list(REGIONS)
    for row in per_region.itertuples():
        region = row.measure.split()[1]
        expected = REGIONS.index(region) + (10.0 if row.relation == "cross" else 0.0)
        assert row.value == pytest.approx(expected, abs=1e-12), row
        assert row.measure == f"dense {region} region, neutral frames (mm)"
