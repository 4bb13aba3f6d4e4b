"""aam_dense: the landmark-constrained dense flow, against planted warps."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.registration.dense_flow import (fill_displacement, track_aam_dense, unfold,
                                             warp_points)
from d3dfacs.registration.synthetic import planted_sequence
from d3dfacs.registration.track import track_aam_tps
from d3dfacs.registration.warp import fold_mask, identity_warp

SHAPE = (128, 160)
ANNOTATED = (0, 5, 9)


@pytest.fixture(scope="module")
def seq():
    return planted_sequence(SHAPE, 10)


def _face(seq):
    return cv2.erode(seq.mask.astype(np.uint8), np.ones((5, 5))).astype(bool)


def _masks(seq):
    return np.repeat(seq.mask[None], len(seq.frames), axis=0)


@pytest.mark.slow
def test_beats_aam_tps_over_the_face_without_folds(seq):
    annotated = {i: seq.landmarks[i] for i in ANNOTATED}
    dense = track_aam_dense(seq.frames, 0, annotated, masks=_masks(seq))
    tps = track_aam_tps(seq.frames, 0, annotated)
    face = _face(seq)
    err = {name: np.linalg.norm(r.warps[-1] - seq.warps[-1], axis=-1)[face].mean()
           for name, r in (("dense", dense), ("tps", tps))}
    untouched = np.linalg.norm(seq.warps[-1] - identity_warp(SHAPE), axis=-1)[face].mean()
    assert err["dense"] < 0.6 * err["tps"], err
    assert err["dense"] < 0.3 * untouched, (err, untouched)
    assert dense.folds.max() == 0 and dense.method == "aam_dense"
    # reported landmarks are the warp's own: W_t(L_neutral)
    assert np.allclose(dense.landmarks[-1], warp_points(dense.warps[-1], dense.landmarks[0]),
                       atol=1e-3)
    lm = np.linalg.norm(dense.landmarks[1:] - seq.landmarks[1:], axis=-1).mean()
    assert lm < 0.5


@pytest.mark.slow
def test_occluded_disc_does_not_pull_the_warp(seq):
    """A disc of the last frame is replaced by noise and marked uncovered:
    the warp elsewhere stays as good as without it (coverage + FB check)."""
    frames = [f.copy() for f in seq.frames]
    masks = _masks(seq).copy()
    rows, cols = SHAPE
    y, x = np.mgrid[0:rows, 0:cols]
    disc = (x - 0.45 * cols) ** 2 + (y - 0.55 * rows) ** 2 < (0.1 * rows) ** 2
    rng = np.random.default_rng(3)
    frames[-1][disc] = rng.integers(0, 255, size=frames[-1][disc].shape, dtype=np.uint8)
    masks[-1][disc] = False
    annotated = {i: seq.landmarks[i] for i in ANNOTATED}
    clean = track_aam_dense(seq.frames, 0, annotated, masks=_masks(seq))
    hurt = track_aam_dense(frames, 0, annotated, masks=masks)
    far = _face(seq) & ~cv2.dilate(disc.astype(np.uint8), np.ones((25, 25))).astype(bool)
    e_clean = np.linalg.norm(clean.warps[-1] - seq.warps[-1], axis=-1)[far].mean()
    e_hurt = np.linalg.norm(hurt.warps[-1] - seq.warps[-1], axis=-1)[far].mean()
    assert e_hurt < e_clean + 0.1
    assert hurt.folds.max() == 0


def test_fill_displacement_extends_a_constant_field():
    flow = np.zeros((64, 80, 2), np.float32)
    flow[..., 0], flow[..., 1] = 2.5, -1.0
    weight = np.zeros((64, 80), np.float32)
    weight[20:40, 30:50] = 1.0
    flow[weight == 0] = 99.0                  # never read where the weight is 0
    out = fill_displacement(flow, weight, [2.0, 8.0, 32.0])
    assert np.allclose(out[..., 0], 2.5, atol=1e-4) and np.allclose(out[..., 1], -1.0, atol=1e-4)
    # a pinned (zero) constraint pulls the value toward 0 there only
    zero = np.zeros_like(weight)
    zero[30, 40] = 1e4
    pinned = fill_displacement(flow, weight, [2.0], zero)
    assert abs(pinned[30, 40, 0]) < 0.05 and abs(pinned[20, 30, 0] - 2.5) < 0.2


def test_unfold_removes_a_planted_fold():
    rows, cols = 64, 64
    base = identity_warp((rows, cols))
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    bump = 12.0 * np.exp(-((x - 32) ** 2 + (y - 32) ** 2) / (2 * 3.0 ** 2))
    warp = base.copy()
    warp[..., 0] += bump                      # 12 px over a 3 px Gaussian folds
    region = np.ones((rows, cols), bool)
    assert fold_mask(warp).any()
    fixed = unfold(base, warp, region, rounds=6, sigma_px=3.0)
    assert not fold_mask(fixed).any()
    assert np.abs(fixed - warp)[np.hypot(x - 32, y - 32) > 25].max() < 0.5


def test_needs_masks_and_annotations(seq):
    with pytest.raises(ParameterError, match="annotations"):
        track_aam_dense(seq.frames, 0, None, masks=_masks(seq))
    with pytest.raises(ParameterError, match="mask"):
        track_aam_dense(seq.frames, 0, {i: seq.landmarks[i] for i in ANNOTATED}, masks=None)
