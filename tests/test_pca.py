"""Streaming PCA against a dense SVD, on generated low-rank + noise data."""
import tracemalloc

import numpy as np
import pytest
import zarr
from scipy.linalg import subspace_angles

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.pca import dense_pca, streaming_pca

RANK = 8
SPECTRUM = np.geomspace(40.0, 2.0, RANK)


def low_rank_rows(n, d, seed=0, noise=0.05, offset=100.0):
    """Rows ``offset + scores @ basis + noise`` with a known decaying spectrum."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(np.random.default_rng(1234).normal(size=(d, RANK)))[0].T
    scores = rng.normal(size=(n, RANK)) * SPECTRUM
    return (offset + scores @ basis + noise * rng.normal(size=(n, d))).astype(np.float32)


@pytest.fixture(scope="module")
def data():
    x = low_rank_rows(600, 900)
    return x, dense_pca(x, n_components=RANK)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gram", "randomized", "incremental"])
def test_streaming_matches_dense_svd(data, method):
    x, reference = data
    result = streaming_pca(x, n_components=RANK, method=method, block_size=64)
    assert result.method == method
    assert result.n_samples == len(x)
    np.testing.assert_allclose(result.mean, reference.mean, atol=1e-4)
    np.testing.assert_allclose(result.eigenvalues, reference.eigenvalues, rtol=1e-3)
    np.testing.assert_allclose(result.total_variance, reference.total_variance, rtol=1e-5)
    angles = np.degrees(subspace_angles(result.components.T.astype(np.float64),
                                        reference.components.T))
    assert angles.max() < 0.5
    # Each component individually, with the same sign convention.
    cosines = np.sum(result.components * reference.components, axis=1)
    assert cosines.min() > 0.999
    gram = result.components.astype(np.float64) @ result.components.T
    np.testing.assert_allclose(gram, np.eye(RANK), atol=1e-5)


@pytest.mark.slow
def test_zarr_source_and_callable_agree(data, tmp_path):
    x, _ = data
    store = zarr.open_array(tmp_path / "rows.zarr", mode="w", shape=x.shape,
                            chunks=(50, x.shape[1]), dtype="float32")
    store[:] = x
    from_zarr = streaming_pca(store, n_components=4, method="randomized", block_size=100)

    def blocks():
        for start in range(0, len(x), 100):
            yield x[start:start + 100]

    from_callable = streaming_pca(blocks, n_components=4, method="randomized")
    np.testing.assert_array_equal(from_zarr.components, from_callable.components)
    np.testing.assert_array_equal(from_zarr.eigenvalues, from_callable.eigenvalues)


def test_blocks_of_meshes_are_flattened():
    x = low_rank_rows(200, 300)
    meshes = x.reshape(200, 100, 3)
    flat = streaming_pca(x, n_components=3, method="gram")
    shaped = streaming_pca(meshes, n_components=3, method="gram", block_size=50)
    np.testing.assert_allclose(shaped.components, flat.components, atol=1e-6)


@pytest.mark.slow
def test_variance_kept_picks_fewest_components(data):
    x, _ = data
    full = dense_pca(x)
    cumulative = np.cumsum(full.explained_variance_ratio)
    for kept in (0.5, 0.9, 0.99):
        expected = int(np.argmax(cumulative >= kept) + 1)
        for method in ("gram", "randomized"):
            result = streaming_pca(x, variance_kept=kept, method=method, max_components=20)
            assert result.n_components == expected
            assert result.explained_variance_ratio.sum() >= kept
            assert result.explained_variance_ratio[:-1].sum() < kept


def test_auto_picks_gram_for_few_rows_and_randomized_for_many():
    assert streaming_pca(low_rank_rows(100, 50), n_components=2).method == "gram"
    many = low_rank_rows(1100, 20, noise=0.5)
    assert streaming_pca(many, n_components=2).method == "randomized"


def test_seed_makes_randomized_deterministic(data):
    x, _ = data
    a = streaming_pca(x, n_components=3, method="randomized", seed=7)
    b = streaming_pca(x, n_components=3, method="randomized", seed=7)
    np.testing.assert_array_equal(a.components, b.components)


def _peak_bytes(method, n_rows, d=1500, block=100):
    import sklearn.decomposition  # noqa: F401  (imported here, its import is not counted)

    def blocks():
        # Blocks are made on the fly, so only one is ever alive.
        for i in range(n_rows // block):
            yield low_rank_rows(block, d, seed=i)

    tracemalloc.start()
    streaming_pca(blocks, n_components=10, method=method)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


@pytest.mark.slow
@pytest.mark.parametrize("method", ["randomized", "incremental"])
def test_memory_does_not_grow_with_rows(method):
    small = _peak_bytes(method, 400)
    large = _peak_bytes(method, 1600)
    assert large < 1.3 * small


def test_errors_are_parameter_errors():
    with pytest.raises(ParameterError, match="no data"):
        streaming_pca(lambda: iter([]), n_components=2, method="randomized")
    with pytest.raises(ParameterError, match="method"):
        streaming_pca(np.zeros((5, 3)), method="svd")
    with pytest.raises(ParameterError, match="variance_kept"):
        streaming_pca(np.zeros((5, 3)), variance_kept=1.5)
    with pytest.raises(ParameterError, match="at least 2"):
        streaming_pca(np.ones((1, 3)), method="gram")
