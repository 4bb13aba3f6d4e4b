"""EM-PCA (d3dfacs.geometry.missing_pca) against a planted low-rank matrix
with entries removed at random and in blocks."""
import numpy as np
import pytest
from scipy import ndimage

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.missing_pca import em_pca, impute_rows, missing_flags
from d3dfacs.geometry.pca import dense_pca

N, D, K, SIGMA = 240, 360, 5, 1.0


def _planted(seed=0):
    """Rows = mean + smooth rank-K signal (scores ~30 sigma) + N(0, SIGMA²) noise."""
    rng = np.random.default_rng(seed)
    basis = ndimage.gaussian_filter1d(rng.normal(size=(K, D)), 6.0, axis=1)
    basis = np.linalg.qr(basis.T)[0].T                       # orthonormal (K, D), smooth
    scores = rng.normal(size=(N, K)) * np.array([60, 50, 40, 35, 30])
    mean = 100 + 20 * np.sin(np.linspace(0, 3, D))
    clean = mean + scores @ basis
    noisy = clean + rng.normal(scale=SIGMA, size=(N, D))
    missing = rng.random((N, D)) < 0.15                      # scattered misses
    for i in rng.choice(N, N // 3, replace=False):           # plus a 60-wide hole per row
        start = rng.integers(0, D - 60)
        missing[i, start:start + 60] = True
    return clean, noisy, missing, basis


def _nearest_fill(rows, missing):
    """Each missing entry takes the nearest observed entry of its row
    (the 1-D analogue of the nearest-pixel fill)."""
    out = rows.copy()
    for i in range(len(rows)):
        index = ndimage.distance_transform_edt(missing[i], return_distances=False,
                                               return_indices=True)[0]
        out[i] = rows[i, index]
    return out


def _sin_largest_angle(a, b):
    """sin of the largest principal angle between the row spaces of a and b."""
    qa, qb = np.linalg.qr(a.T)[0], np.linalg.qr(b.T)[0]
    cos = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return float(np.sqrt(max(0.0, 1 - cos.min() ** 2)))


def test_em_recovers_planted_entries_and_subspace_far_better_than_nearest_fill():
    clean, noisy, missing, basis = _planted()
    data = np.where(missing, -1e6, noisy)  # missing entries hold garbage: must never be read
    fit = em_pca(data, missing, n_components=K, n_em=30, tol=1e-3, block_size=64)
    em = impute_rows(data, missing, fit.pca, fit.pca.mean)
    nearest = _nearest_fill(np.where(missing, 0, noisy), missing)
    nearest_pca = dense_pca(nearest, n_components=K)

    em_rms = np.sqrt(np.mean((em - clean)[missing] ** 2))
    nearest_rms = np.sqrt(np.mean((nearest - clean)[missing] ** 2))
    # Bound from the noise: a row's K parameters come from >= ~250 observed
    # entries of noise SIGMA, so the imputation error is of order
    # SIGMA * sqrt(K / 250) ~ 0.14 SIGMA, plus the subspace's own error;
    # 0.5 SIGMA leaves room for both. Nearest fill errs by the signal's
    # change across a hole (tens of SIGMA in the 60-wide holes).
    assert em_rms < 0.5 * SIGMA, em_rms
    assert em_rms < 0.1 * nearest_rms, (em_rms, nearest_rms)
    column_mean = np.nanmean(np.where(missing, np.nan, noisy), axis=0)
    mean_rms = np.sqrt(np.mean((np.where(missing, column_mean, noisy) - clean)[missing] ** 2))
    assert em_rms < 0.1 * mean_rms, (em_rms, mean_rms)
    hole = missing & ndimage.binary_erosion(missing, structure=np.ones((1, 9)))
    assert np.sqrt(np.mean((em - clean)[hole] ** 2)) < 0.5 * SIGMA
    # Subspace: the noise alone tilts even the complete data's PCA (sin ~
    # SIGMA sqrt(D) / (30 sqrt(N)) ~ 0.04); EM stays near that floor, nearest
    # fill's subspace is much further off.
    em_angle = _sin_largest_angle(fit.pca.components, basis)
    floor = _sin_largest_angle(dense_pca(noisy, n_components=K).components, basis)
    nearest_angle = _sin_largest_angle(nearest_pca.components, basis)
    assert em_angle < 1.25 * floor, (em_angle, floor)
    assert em_angle < 0.5 * nearest_angle, (em_angle, nearest_angle)
    # Observed entries are kept exactly; EM converged (monotone-ish changes, stopping).
    assert np.array_equal(em[~missing], noisy[~missing])
    assert fit.changes[-1] < fit.changes[0]
    assert 0.15 < fit.missing_share < 0.35


def test_without_missing_entries_em_is_the_ordinary_pca():
    _, noisy, _, _ = _planted(1)
    fit = em_pca(noisy, np.zeros(noisy.shape, bool), n_components=K)
    exact = dense_pca(noisy, n_components=K)
    np.testing.assert_allclose(fit.pca.mean, exact.mean, atol=1e-4)
    np.testing.assert_allclose(np.abs(fit.pca.components @ exact.components.T), np.eye(K),
                               atol=1e-3)
    assert fit.n_iter == 1 and fit.missing_share == 0


def test_per_vertex_flags_cover_each_vertex_channels():
    flags = np.array([[True, False]])
    np.testing.assert_array_equal(missing_flags(flags, 1, 6),
                                  [[True, True, True, False, False, False]])
    with pytest.raises(ParameterError, match="does not divide"):
        missing_flags(np.zeros((1, 4), bool), 1, 6)


def test_progress_is_reported_over_every_pass():
    _, noisy, missing, _ = _planted(2)
    calls = []
    em_pca(noisy, missing, n_components=K, n_em=2, block_size=100,
           on_block=lambda done, total: calls.append(done))
    assert calls == sorted(calls) and len(calls) > 3 * 3  # mean pass + 2 E-steps + PCAs
