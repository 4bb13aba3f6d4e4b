"""Sequence trackers recover a planted warp; LK drifts, the AAM does not."""
import cv2
import numpy as np
import pytest
from scipy.spatial import Delaunay

from d3dfacs.errors import D3dfacsError, ParameterError
from d3dfacs.registration.synthetic import bump_field, planted_sequence
from d3dfacs.registration.tps import dense_tps_warp
from d3dfacs.registration.track import (chain_to_template, register_to_template,
                                        select_neutral, track_aam_flow, track_aam_tps,
                                        track_lk, track_lk_tps)
from d3dfacs.registration.warp import identity_warp

SHAPE = (128, 160)
ANNOTATED = (0, 5, 9)
# Mean warp error (px) at the last frame; 6 px peak motion. Documented in
# schemas/registration.md with the measured values.
BOUNDS = {"lk": 1.0, "lk_tps": 1.0, "aam_tps": 0.5, "aam_flow": 0.5}


@pytest.fixture(scope="module")
def seq():
    return planted_sequence(SHAPE, 10)


@pytest.fixture(scope="module")
def regions(seq):
    face = cv2.erode(seq.mask.astype(np.uint8), np.ones((5, 5))).astype(bool)
    rows, cols = SHAPE
    y, x = np.mgrid[0:rows, 0:cols]
    hull = Delaunay(seq.landmarks[0]).find_simplex(
        np.column_stack([x.ravel(), y.ravel()])).reshape(SHAPE) >= 0
    return {"face": face, "hull": hull}


def annotations(seq):
    return {i: seq.landmarks[i] for i in ANNOTATED}


def run(method, seq, **kw):
    if method == "lk":
        return track_lk(seq.frames, 0, seq.landmarks[0], **kw)
    if method == "lk_tps":
        return track_lk_tps(seq.frames, 0, seq.landmarks[0], mask=seq.mask, **kw)
    if method == "aam_tps":
        return track_aam_tps(seq.frames, 0, annotations(seq), **kw)
    return track_aam_flow(seq.frames, 0, annotations(seq), mask=seq.mask, **kw)


@pytest.fixture(scope="module")
def results(seq):
    return {m: run(m, seq) for m in BOUNDS}


@pytest.mark.parametrize("method", list(BOUNDS))
def test_recovers_planted_warp(results, seq, regions, method):
    result = results[method]
    n = len(seq.frames)
    assert result.warps.shape == (n,) + SHAPE + (2,) and result.warps.dtype == np.float32
    for name, dtype in (("residual", np.float32), ("folds", np.int32),
                        ("converged", bool), ("reinitialised", bool)):
        assert getattr(result, name).shape == (n,) and getattr(result, name).dtype == dtype
    assert result.landmarks.shape == (n, 47, 2)
    assert np.array_equal(result.warps[0], identity_warp(SHAPE))
    # aam_tps is a TPS through the landmarks: judged inside their hull.
    region = regions["hull" if method == "aam_tps" else "face"]
    error = np.linalg.norm(result.warps[-1] - seq.warps[-1], axis=-1)[region].mean()
    untouched = np.linalg.norm(seq.warps[-1] - identity_warp(SHAPE), axis=-1)[region].mean()
    assert error < BOUNDS[method]
    assert error < 0.5 * untouched
    assert result.folds.max() == 0


def test_aam_flow_improves_on_aam_tps_over_the_face(results, seq, regions):
    face = regions["face"]
    tps = np.linalg.norm(results["aam_tps"].warps[-1] - seq.warps[-1], axis=-1)[face].mean()
    flow = np.linalg.norm(results["aam_flow"].warps[-1] - seq.warps[-1], axis=-1)[face].mean()
    assert flow < tps


@pytest.mark.slow
def test_lk_drifts_and_aam_does_not(results, seq):
    lk = np.linalg.norm(results["lk"].landmarks - seq.landmarks, axis=-1).mean(axis=1)
    assert lk[-1] > lk[2]
    # AAM landmarks without substituting the annotations at annotated frames.
    aam = track_aam_tps(seq.frames, 0, annotations(seq), use_annotations=False)
    error = np.linalg.norm(aam.landmarks - seq.landmarks, axis=-1).mean(axis=1)
    assert error.mean() < lk.mean()
    assert error.max() < 0.3
    assert aam.converged.all() and not aam.reinitialised.any()


@pytest.mark.slow
def test_tracker_reinitialises_after_a_garbage_frame(seq):
    frames = seq.frames.copy()
    frames[4] = np.random.default_rng(9).integers(0, 256, frames[4].shape, dtype=np.uint8)
    result = track_aam_tps(frames, 0, annotations(seq), use_annotations=False)
    assert result.reinitialised[4] and not result.converged[4]
    assert np.allclose(result.landmarks[4], result.landmarks[3])
    after = np.linalg.norm(result.landmarks[5:] - seq.landmarks[5:], axis=-1).mean()
    assert after < 0.3
    assert not result.reinitialised[5:].any()


def test_missing_annotations_raise(seq):
    for bad in (None, {}, {0: seq.landmarks[0]}, {0: seq.landmarks[0], 12: seq.landmarks[0]},
                {0: seq.landmarks[0], 5: seq.landmarks[5][:40]}):
        with pytest.raises(ParameterError) as info:
            track_aam_tps(seq.frames, 0, bad)
        assert isinstance(info.value, D3dfacsError) and str(info.value)
    with pytest.raises(ParameterError):
        track_lk(seq.frames, 10)


def test_select_neutral():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(47, 2)) * 20 + 60
    landmarks = np.stack([base + rng.normal(0, s, base.shape) for s in (3, 0.1, 2, 4, 8, 8, 8)])
    assert select_neutral(None, "least_deformed", landmarks=landmarks) == 1
    images = [np.full((8, 8), v, np.float32) for v in (10, 50, 12, 11, 90, 95, 9)]
    assert select_neutral(images, "least_deformed") == 2  # the median frame
    assert select_neutral(images, "first") == 0
    assert select_neutral(images, "index", index=4) == 4
    with pytest.raises(ParameterError):
        select_neutral(images, "index", index=9)
    with pytest.raises(ParameterError):
        select_neutral(images, "median")


def test_register_to_template_and_chain(seq):
    neutral = seq.landmarks[0].astype(np.float64)
    template = neutral * 1.05 + [3.0, -2.0] + bump_field(neutral, SHAPE, 2.0)
    warp = register_to_template(neutral, template, SHAPE)
    # Template landmark pixels map onto the neutral's landmarks.
    lookup = cv2.remap(warp, template[None, :, 0].astype(np.float32),
                       template[None, :, 1].astype(np.float32), cv2.INTER_LINEAR)[0]
    assert np.linalg.norm(lookup - neutral, axis=1).max() < 0.1
    frame_warps = np.stack([identity_warp(SHAPE), seq.warps[-1]])
    chained = chain_to_template(frame_warps, warp)
    assert np.abs(chained[0] - warp).max() < 1e-3
    # Frame 9 -> template: the TPS from template landmarks to frame 9's.
    direct = dense_tps_warp(template, seq.landmarks[-1], SHAPE)
    y, x = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    hull = Delaunay(template).find_simplex(np.column_stack([x.ravel(), y.ravel()])).reshape(SHAPE) >= 0
    assert np.linalg.norm(chained[1] - direct, axis=-1)[hull].mean() < 0.5


def _synthetic_sequence(n_holes, n_frames=10, shape=(192, 240)):
    """A synthetic AU sequence (12+25, head motion) rendered with or without holes;
    every frame's ground-truth canonical image comes with it."""
    from d3dfacs.evaluation.dense import canonical_image
    from d3dfacs.synth import make_subject, render_frame
    from d3dfacs.synth.sequence import plan_sequence
    subject = make_subject("Eva", 0)
    plan = plan_sequence(np.random.default_rng(5), (12, 25), [0.8, 0.6], n_frames)
    frames, canon = [], []
    for i in range(n_frames):
        frame = render_frame(subject, plan.weights_at(i), head_pose=plan.head_pose[i],
                             n_vertices=6000, resolution=shape, light_dir=plan.light_dir[i],
                             gain=float(plan.light_gain[i]), rng=np.random.default_rng(100 + i),
                             n_holes=n_holes)
        scan = frame.scan
        frames.append(frame.texture)
        canon.append(canonical_image(scan.canonical_mm, scan.uvs, scan.faces_v, scan.faces_vt,
                                     shape))
    return frames, canon


def _lk_dense_error_mm(frames, canon):
    from d3dfacs.evaluation.dense import dense_error_map
    masks = [m for _, m in canon]
    result = track_lk(frames, 0, masks=masks, fold_region=masks[0])
    errors = [dense_error_map(canon[0][0], canon[0][1], canon[i][0], canon[i][1],
                              result.warps[i]) for i in range(1, len(frames))]
    return float(np.nanmean(np.concatenate([e.ravel() for e in errors])))


@pytest.mark.slow
def test_holes_no_longer_drive_lk_drift():
    # The same sequence scanned with 5 holes per frame and with none: LK tracks
    # covered skin only, so its dense error differs by less than 30%.
    with_holes = _lk_dense_error_mm(*_synthetic_sequence(5))
    without = _lk_dense_error_mm(*_synthetic_sequence(0))
    assert abs(with_holes - without) / without < 0.3, (with_holes, without)
    assert without > 0.05     # the measure does see the motion


def test_lk_masks_must_match_the_frames():
    frames = [np.zeros((32, 40, 3), np.uint8)] * 3
    with pytest.raises(ParameterError, match="masks"):
        track_lk(frames, 0, masks=[np.ones((32, 40), bool)] * 2)
