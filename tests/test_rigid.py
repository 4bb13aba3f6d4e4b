"""Rigid surface alignment (d3dfacs.registration.rigid) against planted truth.

The oracle is the planted transform itself: the target is the source mesh
moved by a known rotation and translation (and cropped or holed), so the
right answer is known exactly and independently of the code. The closed
form is also checked against a brute-force search and scipy's
``Rotation.align_vectors``.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.procrustes import rotation_angle_deg
from d3dfacs.registration.rigid import icp_point_to_plane, kabsch, rigid_align
from d3dfacs.testing import FACE_FEATURES as FEATURES, drop_disc, face_mesh

#: Face-like features on a dome: (x, y, amplitude mm, sigma mm) for the
#: nose, brows, eye sockets, cheeks, lips and chin. They make the surface
#: rigidly unambiguous (a plain dome could spin on itself).
def planted(angle_deg: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    return R, rng.uniform(-5, 5, size=3)


def assert_recovered(R, t, R0, t0):
    # The brief's bound: 0.1 degree and 0.1 mm. The target's vertices are
    # the source's own vertices moved, so the planted pose is an exact zero
    # of the point-to-plane cost; the bound leaves room for convergence only.
    assert rotation_angle_deg(R @ R0.T) < 0.1
    np.testing.assert_array_less(np.abs(t - t0), 0.1)


# -- the closed form ------------------------------------------------------------------

def test_kabsch_equals_brute_force_search_over_rotations():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3)) * 30
    R0, t0 = planted(35.0, seed=1)
    tgt = src @ R0.T + t0 + rng.normal(size=src.shape) * 0.5   # noisy: a true compromise
    R, t, s = kabsch(src, tgt)
    assert s == 1.0 and np.linalg.det(R) == pytest.approx(1.0)

    def cost(rot):
        centred = (src - src.mean(0)) @ rot.T + tgt.mean(0)
        return np.sum((centred - tgt) ** 2)

    # Brute force: 20K random rotations near and far, and a fine local search
    # around the best one; none may beat the closed form.
    candidates = Rotation.random(20000, random_state=2).as_matrix()
    local = (Rotation.from_rotvec(rng.normal(size=(5000, 3)) * 0.01) * Rotation.from_matrix(R))
    best = min(cost(r) for r in np.concatenate([candidates, local.as_matrix()]))
    assert cost(R) <= best + 1e-9
    np.testing.assert_allclose(t, tgt.mean(0) - R @ src.mean(0), atol=1e-9)


def test_kabsch_is_reflection_safe_on_a_mirrored_target():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    tgt = src * [1.0, 1.0, -1.0]                   # a mirror: no rotation matches it
    R, _, _ = kabsch(src, tgt)
    assert np.linalg.det(R) == pytest.approx(1.0)
    oracle, _ = Rotation.align_vectors(tgt - tgt.mean(0), src - src.mean(0))
    np.testing.assert_allclose(R, oracle.as_matrix(), atol=1e-9)


def test_kabsch_recovers_a_planted_scale():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(15, 3)) * 40
    R0, t0 = planted(120.0, seed=4)
    tgt = 1000.0 * src @ R0.T + t0 * 1000.0       # the target in micrometres
    R, t, s = kabsch(src, tgt, scale=True)
    assert s == pytest.approx(1000.0, rel=1e-12)
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, t0 * 1000.0, rtol=1e-9)
    _, _, s_rigid = kabsch(src, tgt)
    assert s_rigid == 1.0


def test_weighted_kabsch_ignores_zero_weight_outliers():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(25, 3)) * 20
    R0, t0 = planted(20.0, seed=5)
    tgt = src @ R0.T + t0
    tgt[:5] += 100.0                                # gross outliers
    weights = np.r_[np.zeros(5), np.ones(20)]
    R, t, _ = kabsch(src, tgt, weights)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-9)


# -- ICP -------------------------------------------------------------------------------

def test_icp_recovers_a_planted_pose_noise_free():
    v, f = face_mesh()
    R0, t0 = planted(8.0)
    result = icp_point_to_plane(v, f, v @ R0.T + t0, f)
    assert result.converged
    assert_recovered(result.R, result.t, R0, t0)
    assert result.rmse_mm < 1e-3
    assert result.inlier_fraction > 0.9


@pytest.mark.parametrize("robust", ["huber", "tukey", "none"])
def test_icp_with_partial_overlap_and_holes_on_both_sides(robust):
    v, f = face_mesh()
    R0, t0 = planted(6.0, seed=7)
    src_faces = drop_disc(v, f, (-25, 30), 15)
    keep = v[:, 1] < 55                             # the target lost its forehead ...
    tgt_faces = drop_disc(v, f, (20, -10), 20)      # ... and has a hole in a cheek
    tgt_faces = tgt_faces[keep[tgt_faces].all(axis=1)]
    result = icp_point_to_plane(v, src_faces, v @ R0.T + t0, tgt_faces, robust=robust)
    assert_recovered(result.R, result.t, R0, t0)
    # The forehead and the target's hole rim have no match.
    assert 0.5 < result.inlier_fraction < 0.9


def test_robust_icp_resists_a_deformed_patch_that_plain_icp_follows():
    # 10% of the target pushed out by 8 mm (a puffed cheek): least squares
    # tilts towards it, Tukey's weights drop it.
    v, f = face_mesh()
    R0, t0 = planted(5.0, seed=8)
    moved = v.copy()
    patch = np.hypot(v[:, 0] - 40, v[:, 1] + 15) < 20
    moved[patch, 2] += 8.0
    target = moved @ R0.T + t0
    tukey = icp_point_to_plane(v, f, target, f, robust="tukey")
    plain = icp_point_to_plane(v, f, target, f, robust="none", reject_mm=50.0)
    assert_recovered(tukey.R, tukey.t, R0, t0)
    assert rotation_angle_deg(plain.R @ R0.T) > rotation_angle_deg(tukey.R @ R0.T)


def test_rigid_align_uses_landmarks_to_start_far_away():
    v, f = face_mesh()
    R0, t0 = planted(70.0, seed=9)                  # far beyond ICP's basin
    t0 = t0 * 20                                     # and 100 mm away
    target = v @ R0.T + t0
    landmarks = v[[np.argmin(np.hypot(v[:, 0] - x, v[:, 1] - y))
                   for x, y, _, _ in FEATURES]]
    noisy = landmarks + np.random.default_rng(9).normal(size=landmarks.shape)  # 1 mm clicks
    result = rigid_align(v, f, target, f, noisy, landmarks @ R0.T + t0)
    assert_recovered(result.R, result.t, R0, t0)
    alone = icp_point_to_plane(v, f, target, f)
    assert rotation_angle_deg(alone.R @ R0.T) > 1.0   # the landmarks were needed


# -- bad input ---------------------------------------------------------------------------

def test_bad_input_is_a_parameter_error():
    v, f = face_mesh(10.0)
    bad_faces = f.copy()
    bad_faces[0, 0] = len(v)
    nan = v.copy()
    nan[3, 1] = np.nan
    with pytest.raises(ParameterError, match="indices"):
        icp_point_to_plane(v, bad_faces, v, f)
    with pytest.raises(ParameterError, match="finite"):
        icp_point_to_plane(v, f, nan, f)
    with pytest.raises(ParameterError, match="robust"):
        icp_point_to_plane(v, f, v, f, robust="cauchy")
    with pytest.raises(ParameterError, match="reject_mm"):
        icp_point_to_plane(v, f, v, f, reject_mm=-1)
    with pytest.raises(ParameterError, match="rotation"):
        icp_point_to_plane(v, f, v, f, init=(np.diag([1.0, 1.0, -1.0]), np.zeros(3)))
    with pytest.raises(ParameterError, match="same shape"):
        kabsch(v[:5], v[:6])
    with pytest.raises(ParameterError, match="both"):
        rigid_align(v, f, v, f, source_landmarks=v[:4])
