"""Procrustes alignment on generated meshes with planted poses and deformations."""
import numpy as np
import pytest
import zarr
from scipy.spatial.transform import Rotation

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.procrustes import (align_batch, align_rigid, apply_pose,
                                         generalised_procrustes, remove_pose, robust_procrustes,
                                         rotation_angle_deg)


def face_surface(rows=30, cols=40):
    """A face-like height field on a partial cylinder (mm), with a nose."""
    s, t = np.meshgrid(np.linspace(0.02, 0.98, cols), np.linspace(0.02, 0.98, rows))
    theta = (s.ravel() - 0.5) * np.pi * 0.9
    y = (t.ravel() - 0.5) * 200.0
    radius = 80.0 - 0.001 * y ** 2
    x, z = radius * np.sin(theta), radius * np.cos(theta)
    z = z + 22 * np.exp(-(x ** 2 / (2 * 9 ** 2) + (y + 5) ** 2 / (2 * 18 ** 2)))
    return np.stack([x, y, z], axis=1)


def deformation_fields(v):
    """Two smooth displacement fields (mm): a jaw drop and a brow raise."""
    jaw = np.exp(-(v[:, 0] ** 2 / (2 * 40 ** 2) + (v[:, 1] + 70) ** 2 / (2 * 25 ** 2)))
    brow = np.exp(-(v[:, 0] ** 2 / (2 * 50 ** 2) + (v[:, 1] - 45) ** 2 / (2 * 10 ** 2)))
    return np.stack([np.outer(jaw, [0, -10, -2]), np.outer(brow, [0, 6, 0])])


def posed(shapes, rng, *, angle_sd=0.3, shift_mm=20.0, scales=None):
    n = len(shapes)
    R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * angle_sd).as_matrix()
    t = rng.normal(size=(n, 3)) * shift_mm
    s = np.ones(n) if scales is None else scales
    raw = s[:, None, None] * np.einsum("fij,fnj->fni", R, shapes) + t[:, None, :]
    return raw, R, t


@pytest.fixture(scope="module")
def corpus():
    rng = np.random.default_rng(1)
    base = face_surface()
    fields = deformation_fields(base)
    activations = rng.uniform(0, 1, size=(60, 2))
    shapes = base + np.einsum("fa,anj->fnj", activations, fields)
    raw, R, t = posed(shapes, rng)
    return {"base": base, "shapes": shapes, "raw": raw.astype(np.float32), "R": R, "t": t}


def test_align_rigid_recovers_planted_rotation_noise_free():
    rng = np.random.default_rng(0)
    source = face_surface()
    for R_true in Rotation.random(20, random_state=3).as_matrix():
        t_true = rng.normal(size=3) * 50
        target = source @ R_true.T + t_true
        R, t, s = align_rigid(source, target)
        assert rotation_angle_deg(R.T @ R_true) < 0.01
        np.testing.assert_allclose(t, t_true, atol=1e-6)
        assert s == 1.0
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_align_rigid_never_returns_a_reflection():
    source = face_surface()
    mirrored = source * [-1, 1, 1]
    R, _, _ = align_rigid(source, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # The best proper rotation cannot reach a mirror image.
    assert np.sqrt(np.mean(np.sum((source @ R.T - mirrored) ** 2, axis=1))) > 1.0


def test_similarity_mode_recovers_planted_scale():
    source = face_surface()
    R_true = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    target = 1.37 * source @ R_true.T + [5.0, -3.0, 40.0]
    R, t, s = align_rigid(source, target, scaling=True)
    assert s == pytest.approx(1.37, rel=1e-9)
    assert rotation_angle_deg(R.T @ R_true) < 0.01
    _, _, s_rigid = align_rigid(source, target)
    assert s_rigid == 1.0


def test_zero_weights_ignore_outlier_vertices():
    source = face_surface()
    R_true = Rotation.from_rotvec([0.1, 0.3, -0.2]).as_matrix()
    target = source @ R_true.T + [1.0, 2.0, 3.0]
    target[:50] += 30.0  # a badly tracked patch
    weights = np.ones(len(source))
    weights[:50] = 0.0
    R, t, _ = align_rigid(source, target, weights=weights)
    assert rotation_angle_deg(R.T @ R_true) < 0.01
    np.testing.assert_allclose(t, [1.0, 2.0, 3.0], atol=1e-6)
    R_unweighted, _, _ = align_rigid(source, target)
    assert rotation_angle_deg(R_unweighted.T @ R_true) > 0.01


def test_align_batch_matches_one_at_a_time(corpus):
    R, t, s = align_batch(corpus["raw"][:5], corpus["base"])
    for i in range(5):
        R1, t1, _ = align_rigid(corpus["raw"][i], corpus["base"])
        np.testing.assert_allclose(R[i], R1, atol=1e-12)
        np.testing.assert_allclose(t[i], t1, atol=1e-9)


def test_gpa_leaves_only_the_planted_deformation(corpus):
    result = generalised_procrustes(corpus["raw"])
    assert result.converged
    shapes = corpus["shapes"]
    # The planted non-rigid part: each unposed shape against their mean,
    # optimally aligned (what an oracle that knew the poses would leave).
    true_mean = shapes.mean(axis=0)
    R, t, _ = align_batch(shapes, true_mean)
    oracle = np.einsum("fij,fnj->fni", R, shapes) + t[:, None, :]
    planted = np.sqrt(np.mean(np.sum((oracle - true_mean) ** 2, axis=2), axis=1))
    assert result.rms_before_mm.mean() > 20 * planted.mean()
    np.testing.assert_allclose(result.rms_after_mm, planted, rtol=0.05, atol=0.02)
    # The Procrustes mean is the true mean up to a rigid motion.
    R, t, _ = align_rigid(result.mean_mm, true_mean)
    residual = result.mean_mm @ R.T + t - true_mean
    assert np.sqrt(np.mean(np.sum(residual ** 2, axis=1))) < 0.05


def test_gpa_recovers_relative_rotations_of_identical_shapes():
    rng = np.random.default_rng(5)
    base = face_surface()
    raw, R_true, _ = posed(np.repeat(base[None], 12, axis=0), rng, angle_sd=0.6)
    result = generalised_procrustes(raw, tol=1e-9)
    R = result.poses[:, :3, :3]
    for i in range(1, 12):
        relative_true = R_true[i] @ R_true[0].T
        relative = R[i] @ R[0].T
        assert rotation_angle_deg(relative.T @ relative_true) < 0.01
    assert result.rms_after_mm.max() < 1e-4


def test_similarity_gpa_recovers_relative_scales():
    rng = np.random.default_rng(6)
    base = face_surface()
    scales = rng.uniform(0.8, 1.25, size=10)
    raw, _, _ = posed(np.repeat(base[None], 10, axis=0), rng, scales=scales)
    result = generalised_procrustes(raw, scaling=True, tol=1e-9)
    pose_scale = np.cbrt(np.linalg.det(result.poses[:, :3, :3]))
    np.testing.assert_allclose(pose_scale / pose_scale[0], scales / scales[0], rtol=1e-6)
    assert result.rms_after_mm.max() < 1e-3
    # The mean keeps the reference's size instead of shrinking.
    size = np.sqrt(np.sum((base - base.mean(0)) ** 2)) * scales[0]
    assert np.sqrt(np.sum(result.mean_mm ** 2)) == pytest.approx(size, rel=1e-6)


def test_pose_round_trip(corpus):
    result = generalised_procrustes(corpus["raw"])
    aligned = remove_pose(corpus["raw"], result.poses)
    np.testing.assert_allclose(aligned, result.aligned, atol=1e-3)
    back = apply_pose(result.aligned, result.poses)
    np.testing.assert_allclose(back, corpus["raw"], atol=1e-3)
    assert back.dtype == np.float32


def test_streaming_gpa_equals_in_memory(corpus, tmp_path):
    raw = corpus["raw"]
    reference = generalised_procrustes(raw, block_size=len(raw))
    store = zarr.open_array(tmp_path / "raw.zarr", mode="w", shape=raw.shape,
                            chunks=(5, raw.shape[1], 3), dtype="float32")
    store[:] = raw
    out = zarr.open_array(tmp_path / "aligned.zarr", mode="w", shape=raw.shape,
                          chunks=(5, raw.shape[1], 3), dtype="float32")
    from_zarr = generalised_procrustes(store, block_size=7, out=out)

    def blocks():
        for start in range(0, len(raw), 11):
            yield raw[start:start + 11]

    from_callable = generalised_procrustes(blocks)
    for streamed in (from_zarr, from_callable):
        assert streamed.n_iterations == reference.n_iterations
        np.testing.assert_allclose(streamed.mean_mm, reference.mean_mm, atol=1e-4)
        np.testing.assert_allclose(streamed.poses, reference.poses, atol=1e-6)
        np.testing.assert_allclose(streamed.rms_after_mm, reference.rms_after_mm, atol=1e-4)
    np.testing.assert_allclose(out[:], reference.aligned, atol=1e-4)
    assert from_callable.aligned is None


def test_bad_input_raises_parameter_error():
    with pytest.raises(ParameterError, match="n_points, 2 or 3"):  # 2D and 3D only
        align_rigid(np.zeros((10, 4)), np.zeros((10, 4)))
    with pytest.raises(ParameterError, match="n_points, 3\)"):  # GPA: meshes only
        generalised_procrustes(np.zeros((2, 10, 2)))
    with pytest.raises(ParameterError, match="weights"):
        align_rigid(np.ones((10, 3)), np.ones((10, 3)), weights=np.ones(9))
    with pytest.raises(ParameterError, match="at least one frame"):
        generalised_procrustes(np.zeros((0, 10, 3), dtype=np.float32))
    with pytest.raises(ParameterError, match="max_iter"):
        generalised_procrustes(np.zeros((2, 10, 3)), max_iter=0)


def test_robust_gpa_is_not_fooled_by_a_jaw_drop():
    # a strong jaw drop in half the frames biases a plain rigid fit; fitting on
    # the most rigid vertices recovers the planted head rotation better
    rng = np.random.default_rng(4)
    base = face_surface()
    jaw = deformation_fields(base)[0] * 2.5
    shapes = base + rng.uniform(0, 1, (40, 1, 1)) * jaw
    raw, R, _ = posed(shapes, rng, angle_sd=0.05, shift_mm=5.0)

    def rotation_error_deg(result):
        rel = result.poses[:, :3, :3] @ result.poses[0, :3, :3].T
        rel_true = R @ R[0].T
        return rotation_angle_deg(np.transpose(rel, (0, 2, 1)) @ rel_true).max()

    plain = generalised_procrustes(raw)
    robust, weights = robust_procrustes(raw, rigid_fraction=0.3)
    assert rotation_error_deg(robust) < 0.5 * rotation_error_deg(plain)
    assert weights.sum() == pytest.approx(0.3 * len(base), abs=2)
    moving = np.linalg.norm(jaw, axis=1)
    assert moving[weights > 0].max() < 0.25 * moving.max()  # the jaw core carries no pose
    with pytest.raises(ParameterError):
        robust_procrustes(raw, rigid_fraction=0)
