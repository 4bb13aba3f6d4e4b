"""Thin-plate splines: exact interpolation, affine reproduction, grid error bound."""
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.registration.synthetic import bump_field, face_landmarks
from d3dfacs.registration.tps import dense_tps_warp, evaluate_tps, fit_tps

# Documented in schemas/registration.md (default grid step, cubic).
GRID_MAX_PX = 0.05
GRID_P99_PX = 0.02
CONTROL_PX = 0.01


def bilinear(field, points):
    from scipy.ndimage import map_coordinates
    return np.stack([map_coordinates(field[..., k].astype(np.float64),
                                     [points[:, 1], points[:, 0]], order=1)
                     for k in range(2)], axis=1)


def test_exact_at_control_points():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 300, (60, 2))
    dst = src + rng.normal(0, 5, src.shape)
    model = fit_tps(src, dst)
    assert np.abs(evaluate_tps(model, src) - dst).max() < 1e-6


def test_affine_point_sets_reproduce_the_affine_map():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 200, (30, 2))
    matrix = np.array([[1.1, 0.2], [-0.15, 0.95]])
    offset = np.array([7.0, -3.0])
    model = fit_tps(src, src @ matrix.T + offset)
    assert np.abs(model.weights).max() < 1e-8
    test = rng.uniform(-50, 250, (500, 2))
    assert np.abs(evaluate_tps(model, test) - (test @ matrix.T + offset)).max() < 1e-8
    warp = dense_tps_warp(src, src @ matrix.T + offset, (64, 80))
    y, x = np.mgrid[0:64, 0:80]
    pix = np.stack([x, y], -1).astype(np.float64)
    assert np.abs(warp - (pix @ matrix.T + offset)).max() < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("shape,n_points", [((128, 160), 47), ((256, 320), 200)])
def test_grid_error_within_documented_bound(shape, n_points):
    rng = np.random.default_rng(2)
    rows, cols = shape
    if n_points == 47:
        src = face_landmarks(shape)
    else:
        side = int(np.ceil(np.sqrt(n_points)))
        gx, gy = np.meshgrid(np.linspace(0.15 * cols, 0.85 * cols, side),
                             np.linspace(0.15 * rows, 0.85 * rows, side))
        src = np.column_stack([gx.ravel(), gy.ravel()])[:n_points]
        src += rng.uniform(-0.2, 0.2, src.shape) * (0.7 * cols / side)
    dst = src + bump_field(src, shape, 6.0 * rows / 128) + rng.normal(0, 0.1, src.shape)
    model = fit_tps(src, dst)
    warp = dense_tps_warp(src, dst, shape)
    y, x = np.mgrid[0:rows, 0:cols]
    pix = np.column_stack([x.ravel(), y.ravel()]).astype(np.float64)
    error = np.linalg.norm(warp.reshape(-1, 2) - evaluate_tps(model, pix), axis=1)
    assert error.max() < GRID_MAX_PX
    assert np.percentile(error, 99) < GRID_P99_PX
    # The exact per-pixel path agrees with the exact spline.
    exact = dense_tps_warp(src, dst, shape, grid_step=1)
    assert np.abs(exact.reshape(-1, 2) - evaluate_tps(model, pix)).max() < 1e-3
    # Next to the control points the field is the exact spline (by
    # construction), so a bilinear lookup there matches the exact field's.
    corners = np.floor(src).astype(int)
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        r, c = corners[:, 1] + dy, corners[:, 0] + dx
        assert np.abs(warp[r, c] - exact[r, c]).max() < 1e-3
    assert np.linalg.norm(bilinear(warp, src) - bilinear(exact, src), axis=1).max() < CONTROL_PX
    # ...and within a pixel's bilinear error of the control points' targets.
    assert np.linalg.norm(bilinear(warp, src) - dst, axis=1).max() < 0.05


def test_smoothing_trades_fidelity():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 100, (40, 2))
    dst = src + rng.normal(0, 2, src.shape)
    exact = np.abs(evaluate_tps(fit_tps(src, dst), src) - dst).max()
    smooth = np.abs(evaluate_tps(fit_tps(src, dst, smoothing=1.0), src) - dst).max()
    assert exact < 1e-6 and smooth > 0.1


def test_degenerate_inputs_raise():
    with pytest.raises(ParameterError):
        fit_tps(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ParameterError):
        line = np.column_stack([np.arange(5.0), np.arange(5.0)])
        fit_tps(line, line)
    with pytest.raises(ParameterError):
        fit_tps(np.zeros((4, 2)), np.zeros((5, 2)))
