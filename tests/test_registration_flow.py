"""Dense pyramidal LK and the paper's concatenated flow on planted warps."""
import cv2
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.registration.flow import (concatenated_flow, dense_lk, follow_points,
                                       pairwise_flows, to_gray_u8, track_points)
from d3dfacs.registration.synthetic import planted_sequence, textured_image
from d3dfacs.registration.warp import identity_warp, invert_warp, compose, resample

SHAPE = (128, 160)
# Documented in schemas/registration.md (128x160, 6 px peak, 10 frames,
# 8% gain drift, noise 2 grey levels).
LK_LAST_FRAME_MEAN_PX = 1.0


@pytest.fixture(scope="module")
def seq():
    return planted_sequence(SHAPE, 10)


def interior(mask, pixels=5):
    return cv2.erode(mask.astype(np.uint8), np.ones((pixels, pixels))).astype(bool)


def test_dense_lk_recovers_a_translation():
    image = textured_image(SHAPE, seed=3)
    shift = np.float32([2.5, -1.25])
    moved = resample(image, identity_warp(SHAPE) - shift, border="reflect")
    warp = dense_lk(image, moved)  # over image's pixels, positions in moved
    error = np.linalg.norm(warp - (identity_warp(SHAPE) + shift), axis=-1)
    assert error[16:-16, 16:-16].mean() < 0.1


def test_track_points_reports_lost_points_in_flat_regions():
    image = textured_image(SHAPE, seed=4)
    image[:, :40] = 128
    points = np.array([[20.0, 60.0], [100.0, 60.0]])
    _, found = track_points(image, image, points)
    assert list(found) == [False, True]


def test_concatenated_flow_recovers_planted_warp_and_drifts(seq):
    warps = concatenated_flow(seq.frames, 0)
    assert np.array_equal(warps[0], identity_warp(SHAPE))
    region = interior(seq.mask)
    error = [np.linalg.norm(warps[i] - seq.warps[i], axis=-1)[region].mean()
             for i in range(len(warps))]
    assert error[-1] < LK_LAST_FRAME_MEAN_PX
    # Peak motion is 6 px: the recovered warp is much better than none.
    assert error[-1] < 0.3 * np.linalg.norm(seq.warps[-1] - identity_warp(SHAPE), axis=-1)[region].max()
    assert error[-1] > error[2]  # accumulated drift


def test_neutral_in_the_middle(seq):
    neutral = 5
    pairs = pairwise_flows(seq.frames, neutral)
    assert pairs[neutral] is None
    warps = concatenated_flow(seq.frames, neutral, pairs=pairs)
    assert np.array_equal(warps[neutral], identity_warp(SHAPE))
    # True warp t -> 5 is (t -> 0) after (0 -> 5).
    to_five = invert_warp(seq.warps[neutral])
    region = interior(seq.mask, 15)
    for t in (0, 9):
        truth = compose(seq.warps[t], to_five)
        assert np.linalg.norm(warps[t] - truth, axis=-1)[region].mean() < 0.6
    # Landmarks given in frame 0 are carried to every frame.
    tracked = follow_points(pairs, neutral, seq.landmarks[0], 0)
    assert np.linalg.norm(tracked - seq.landmarks, axis=-1).mean(axis=1).max() < 0.8


def test_gray_conversion_and_errors():
    assert to_gray_u8(np.full((4, 4), 0.5)).max() == 128
    with pytest.raises(ParameterError):
        dense_lk(np.zeros((10, 10), np.uint8), np.zeros((12, 10), np.uint8))
    with pytest.raises(ParameterError):
        pairwise_flows([np.zeros((8, 8), np.uint8)] * 2, 5)
