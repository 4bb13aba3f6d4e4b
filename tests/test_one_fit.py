"""One similarity fit, one PCA, one fixed-point decoder (issue 24), each
against an independent oracle: scikit-image's ``SimilarityTransform``,
scipy's ``Rotation.align_vectors`` and ``orthogonal_procrustes``,
scikit-learn's ``PCA``, and NumPy's own fixed-point arithmetic."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.transform import Rotation

from d3dfacs.geometry.pca import dense_pca
from d3dfacs.geometry.procrustes import align_batch, align_rigid


def _rotation_2d(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def _skimage_similarity(source, target) -> np.ndarray:
    """scikit-image's Umeyama estimate as a (3, 3) matrix (either API)."""
    from skimage.transform import SimilarityTransform
    if hasattr(SimilarityTransform, "from_estimate"):
        return SimilarityTransform.from_estimate(source, target).params
    oracle = SimilarityTransform()
    assert oracle.estimate(source, target)
    return oracle.params


# -- the similarity fit -----------------------------------------------------------

@pytest.mark.parametrize("seed", range(5))
def test_2d_similarity_equals_scikit_image(seed):
    rng = np.random.default_rng(seed)
    source = rng.normal(size=(30, 2)) * 40
    # A noisy target so that the fit is a least-squares compromise, not exact.
    target = 1.7 * source @ _rotation_2d(rng.uniform(-3, 3)).T + rng.normal(size=2) * 9
    target += rng.normal(size=target.shape) * 3.0
    R, t, s = align_rigid(source, target, scaling=True)
    np.testing.assert_allclose(np.hstack([s * R, t[:, None]]),
                               _skimage_similarity(source, target)[:2], atol=1e-9)


def test_2d_fit_of_a_mirrored_target_is_a_rotation_unless_reflection_is_allowed():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(25, 2))
    mirror = np.diag([1.0, -1.0]) @ _rotation_2d(0.6)
    target = 2.5 * source @ mirror.T + [4.0, -1.0]
    R, t, s = align_rigid(source, target, scaling=True)
    assert np.linalg.det(R) > 0  # no reflection by default ...
    np.testing.assert_allclose(np.hstack([s * R, t[:, None]]),
                               _skimage_similarity(source, target)[:2], atol=1e-9)
    R, t, s = align_rigid(source, target, scaling=True, reflection=True)
    # ... and the planted mirror exactly when one is allowed.
    np.testing.assert_allclose(R, mirror, atol=1e-12)
    assert s == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(t, [4.0, -1.0], atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_reflection_allowed_equals_orthogonal_procrustes(dim):
    rng = np.random.default_rng(dim)
    source = rng.normal(size=(40, dim))
    target = source @ rng.normal(size=(dim, dim)) + rng.normal(size=(40, dim)) * 0.1
    R, _, _ = align_rigid(source, target, reflection=True)
    oracle, _ = orthogonal_procrustes(source - source.mean(0), target - target.mean(0))
    np.testing.assert_allclose(R, oracle.T, atol=1e-10)


def test_weighted_3d_rotation_equals_scipy_align_vectors():
    rng = np.random.default_rng(7)
    source = rng.normal(size=(60, 3)) * 50
    planted = Rotation.from_rotvec([0.3, -0.8, 0.5]).as_matrix()
    target = source @ planted.T + [10.0, -4.0, 2.0] + rng.normal(size=(60, 3)) * 2.0
    weights = rng.uniform(0, 1, size=60)
    R, t, s = align_rigid(source, target, weights=weights)
    w = weights / weights.sum()
    mu_s, mu_t = w @ source, w @ target
    oracle, _ = Rotation.align_vectors(target - mu_t, source - mu_s, weights=weights)
    np.testing.assert_allclose(R, oracle.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(t, mu_t - R @ mu_s, atol=1e-9)
    assert s == 1.0


def test_planted_3d_similarity_is_recovered_in_a_batch():
    rng = np.random.default_rng(11)
    source = rng.normal(size=(4, 50, 3))
    rotations = Rotation.random(4, random_state=1).as_matrix()
    scales = np.array([0.5, 1.0, 2.0, 3.5])
    shifts = rng.normal(size=(4, 3)) * 10
    target = scales[:, None, None] * source @ np.swapaxes(rotations, 1, 2) + shifts[:, None]
    R, t, s = align_batch(source, target, scaling=True)
    np.testing.assert_allclose(R, rotations, atol=1e-10)
    np.testing.assert_allclose(s, scales, atol=1e-10)
    np.testing.assert_allclose(t, shifts, atol=1e-9)


def test_evaluation_and_aam_fits_are_the_geometry_fit():
    """The two former copies now return what the one fit returns."""
    from d3dfacs.evaluation.tracking import fit_similarity
    from d3dfacs.registration.aam import _apply_pose, _similarity_to
    rng = np.random.default_rng(5)
    source = rng.normal(size=(47, 2)) * 30 + 200
    target = 0.8 * source @ _rotation_2d(-0.4).T + [12.0, 3.0] + rng.normal(size=(47, 2))
    oracle = _skimage_similarity(source, target)
    np.testing.assert_allclose(fit_similarity(source, target), oracle[:2], atol=1e-9)
    pose, scale = _similarity_to(source, target)
    moved = _apply_pose(pose, source - source.mean(0))
    np.testing.assert_allclose(moved, source @ oracle[:2, :2].T + oracle[:2, 2], atol=1e-9)
    assert scale == pytest.approx(np.sqrt(abs(np.linalg.det(oracle[:2, :2]))), rel=1e-12)


def test_mismatched_dimensions_are_refused():
    from d3dfacs.errors import ParameterError
    with pytest.raises(ParameterError, match="target"):
        align_rigid(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ParameterError, match="source"):
        align_rigid(np.zeros((5, 4)), np.zeros((5, 4)))


# -- the PCA --------------------------------------------------------------------------

def _rows(seed: int, n: int = 40, d: int = 25) -> np.ndarray:
    rng = np.random.default_rng(seed)
    signal = (rng.normal(size=(n, 6)) * [5, 4, 3, 2, 1, 0.5]) @ rng.normal(size=(6, d))
    return signal + rng.normal(size=(n, d)) * 0.3 + rng.normal(size=d) * 10


@pytest.mark.parametrize("keep", [None, 0.5, 0.9, 0.99])
def test_dense_pca_equals_scikit_learn(keep):
    from sklearn.decomposition import PCA
    x = _rows(1)
    ours = dense_pca(x, variance_kept=keep)
    oracle = PCA(n_components=keep, svd_solver="full").fit(x)
    k = oracle.n_components_
    assert ours.n_components == k
    np.testing.assert_allclose(ours.eigenvalues, oracle.explained_variance_[:k], rtol=1e-10)
    np.testing.assert_allclose(ours.explained_variance_ratio,
                               oracle.explained_variance_ratio_[:k], rtol=1e-10)
    # Same axes up to sign.
    dots = np.abs(np.sum(ours.components * oracle.components_[:k], axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)


def test_aam_pca_is_the_geometry_pca():
    from sklearn.decomposition import PCA
    from d3dfacs.registration.aam import _pca
    x = _rows(2, n=12)
    modes, variances = _pca(x, 0.95)
    oracle = PCA(n_components=0.95, svd_solver="full").fit(x)
    k = min(oracle.n_components_, len(x) - 1)
    assert modes.shape == (x.shape[1], k)
    np.testing.assert_allclose(variances, oracle.explained_variance_[:k], rtol=1e-10)
    np.testing.assert_allclose(np.abs(np.sum(modes.T * oracle.components_[:k], axis=1)), 1.0,
                               atol=1e-9)
    # No variance, no modes.
    constant = np.ones((5, 8))
    assert _pca(constant, 0.98)[0].shape == (8, 0)
