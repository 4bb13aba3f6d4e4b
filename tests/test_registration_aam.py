"""Active Appearance Model: building, fitting from perturbed starts, divergence."""
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.registration.aam import (build_aam, fit_aam, is_diverged, model_landmarks,
                                      params_from_landmarks, procrustes_align, warp_to_reference)
from d3dfacs.registration.synthetic import planted_sequence

SHAPE = (128, 160)


@pytest.fixture(scope="module")
def seq():
    return planted_sequence(SHAPE, 10)


@pytest.fixture(scope="module")
def aam(seq):
    index = [0, 5, 9]
    return build_aam(seq.frames[index], seq.landmarks[index])


def test_procrustes_removes_similarity():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(47, 2))
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    shapes = np.stack([base, 3.0 * base @ rot.T + [5, -2]])
    aligned, mean = procrustes_align(shapes)
    assert np.abs(aligned[0] - aligned[1]).max() < 1e-9
    assert abs(np.linalg.norm(mean) - 1) < 1e-12


def test_model_structure(aam, seq):
    assert aam.n_landmarks == 47
    assert 1 <= aam.n_params <= 2  # three samples: at most two modes
    assert aam.shape_modes.shape[1] <= 2 and aam.appearance_modes.shape[1] <= 2
    assert aam.sampling.shape == (len(aam.pixel_faces), 47)
    # Reference frame kept small: ~64 px across.
    assert max(aam.reference_size) <= 64 + 8
    # Annotations are reproduced by the model (they span its modes).
    for i in (0, 5, 9):
        params, pose = params_from_landmarks(aam, seq.landmarks[i], seq.frames[i])
        assert np.linalg.norm(model_landmarks(aam, params, pose) - seq.landmarks[i], axis=1).max() < 0.1
    texture = warp_to_reference(aam, seq.frames[0], seq.landmarks[0])
    assert texture.shape[:2] == aam.reference_size


@pytest.mark.parametrize("shift,angle,scale", [((2.0, -1.5), 0.0, 1.0), ((-1.0, 1.0), 0.04, 1.04)])
def test_fit_converges_from_perturbed_start(aam, seq, shift, angle, scale):
    truth = seq.landmarks[5].astype(np.float64)
    centre = truth.mean(0)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    start = (truth - centre) @ rot.T * scale + centre + shift
    assert np.linalg.norm(start - truth, axis=1).mean() > 1.5
    result = fit_aam(aam, seq.frames[5], start)
    error = np.linalg.norm(result.landmarks - truth, axis=1)
    assert result.converged
    assert error.mean() < 0.3 and error.max() < 1.0
    assert not is_diverged(result, SHAPE)[0]


def test_fit_on_unseen_frame(aam, seq):
    result = fit_aam(aam, seq.frames[3], seq.landmarks[2])
    assert np.linalg.norm(result.landmarks - seq.landmarks[3], axis=1).mean() < 0.3


def test_divergence_flagged_on_garbage(aam, seq):
    good = fit_aam(aam, seq.frames[3], seq.landmarks[3])
    garbage = np.random.default_rng(5).integers(0, 256, seq.frames[0].shape, dtype=np.uint8)
    bad = fit_aam(aam, garbage, seq.landmarks[3])
    diverged, reason = is_diverged(bad, SHAPE, previous_residual=good.residual)
    assert diverged and reason
    assert bad.residual > 5 * good.residual
    # Landmarks leaving the image are flagged too.
    moved = fit_aam(aam, seq.frames[3], seq.landmarks[3])
    outside = type(moved)(**{**moved.__dict__, "landmarks": moved.landmarks + [200.0, 0.0]})
    assert is_diverged(outside, SHAPE)[1] == "landmarks left the image"


def test_two_samples_and_bad_inputs(seq):
    aam2 = build_aam(seq.frames[[0, 9]], seq.landmarks[[0, 9]])
    assert aam2.n_params == 1
    result = fit_aam(aam2, seq.frames[4], seq.landmarks[4] + 1.0)
    assert np.linalg.norm(result.landmarks - seq.landmarks[4], axis=1).mean() < 0.5
    with pytest.raises(ParameterError):
        build_aam(seq.frames[:1], seq.landmarks[:1])
    with pytest.raises(ParameterError):
        build_aam(seq.frames[:2], seq.landmarks[:3])
