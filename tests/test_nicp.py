"""Optimal-step non-rigid ICP (d3dfacs.registration.nicp) against planted truth.

The target is the source mesh deformed by a known smooth field (bumps along
the skin normal, broad bumps and a bend in depth) with a disc of faces cut
from each side, so the true position of every source vertex is known by its
index: the oracle needs none of the code under test. A second case puts
the target in micrometres in another frame (a planted similarity with scale
1000) and gives landmarks.

Bounds, from the geometry rather than the code's output:

- Along the surface normal the matches pin each vertex to the target's
  tangent plane at a vertex up to ``h`` away, which is off the surface by
  at most the sagitta ``kappa h^2 / 8``; with spacing ``h = 4 mm`` and the
  sharpest feature (the nose, amplitude 18 mm, sigma 10 mm: ``kappa ~
  18/10^2 = 0.18 /mm``) that is 0.36 mm.
- Along the surface nothing is measured: the stiffness term decides. There
  is no first-principles bound there, so the test asks that NICP at least
  *halve* the error of doing nothing (which is the displacement itself),
  in the mean and at the worst vertex. When written, the measured ratios
  were about 0.3 (mean) and 0.2 (worst), so the bound is not tight on the
  output.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from d3dfacs.errors import ParameterError
from d3dfacs.registration.nicp import nicp

from d3dfacs.testing import FACE_FEATURES as FEATURES
from d3dfacs.testing import drop_disc, face_mesh, planted_deformation

SPACING_MM = 4.0
SAGITTA_MM = 0.18 * SPACING_MM ** 2 / 8           # 0.36 mm, see the module docstring
SOURCE_HOLE = ((-25.0, 30.0), 15.0)                # an eye socket missing in the source
TARGET_HOLE = ((20.0, -10.0), 18.0)                # a cheek missing in the target


@pytest.fixture(scope="module")
def meshes():
    v, f = face_mesh(SPACING_MM)
    truth = planted_deformation(v, f)
    src_faces = drop_disc(v, f, *SOURCE_HOLE)
    tgt_faces = drop_disc(v, f, *TARGET_HOLE)
    return v, f, truth, src_faces, tgt_faces


def landmark_ids(v: np.ndarray) -> list[int]:
    """Vertices at the features that are not in the source's hole."""
    (hx, hy), hr = SOURCE_HOLE
    spots = [(x, y) for x, y, _, _ in FEATURES if np.hypot(x - hx, y - hy) > hr + SPACING_MM]
    spots += [(-60, 70), (60, 70), (-60, -80), (60, -80)]
    return [int(np.argmin(np.hypot(v[:, 0] - x, v[:, 1] - y))) for x, y in spots]


def check_recovery(result, v, f, truth, to_mm=lambda p: p):
    """The bounds of the module docstring, on the valid vertices."""
    deformed = to_mm(result.vertices)
    error = deformed - truth
    valid = result.valid
    displacement = np.linalg.norm(truth - v, axis=1)
    distance = np.linalg.norm(error, axis=1)
    normals = trimesh.Trimesh(truth, f, process=False).vertex_normals
    along_normal = np.abs(np.einsum("ij,ij->i", error, normals))
    assert valid.mean() > 0.7
    assert np.mean(along_normal[valid]) < SAGITTA_MM
    assert np.mean(distance[valid]) < 0.5 * np.mean(displacement[valid])
    assert np.max(distance[valid]) < 0.5 * np.max(displacement[valid])
    return distance


def test_nicp_recovers_a_planted_deformation_with_holes_on_both_sides(meshes):
    v, f, truth, src_faces, tgt_faces = meshes
    result = nicp(v, src_faces, truth, tgt_faces)
    assert result.vertices.shape == v.shape and result.valid.dtype == bool
    check_recovery(result, v, f, truth)
    # No match where the target has no surface, nor for vertices the
    # source's hole left in no face.
    (cx, cy), r = TARGET_HOLE
    over_hole = np.hypot(v[:, 0] - cx, v[:, 1] - cy) < r - 2 * SPACING_MM
    assert over_hole.any() and not result.valid[over_hole].any()
    unreferenced = ~np.isin(np.arange(len(v)), src_faces)
    assert unreferenced.any() and not result.valid[unreferenced].any()
    assert np.isfinite(result.vertices).all()
    assert result.residual_mm < SAGITTA_MM


def test_nicp_undoes_a_planted_similarity_with_scale_1000_given_landmarks(meshes):
    v, f, truth, src_faces, tgt_faces = meshes
    R0 = Rotation.from_rotvec([0.4, -1.0, 0.3]).as_matrix()        # 63 degrees
    t0 = np.array([2.0e4, -5.0e4, 3.0e5])                           # 0.3 m away, in um
    target_um = 1000.0 * truth @ R0.T + t0
    ids = landmark_ids(v)
    result = nicp(v, src_faces, target_um, tgt_faces, v[ids], target_um[ids])
    # The result is in the target's frame (um); back to mm in the source's
    # frame through the planted transform, not the fitted one.
    check_recovery(result, v, f, truth, to_mm=lambda p: ((p - t0) @ R0) / 1000.0)
    R, t, s = result.similarity
    assert s == pytest.approx(1e-3, rel=0.01)


def test_nicp_without_deformation_is_the_identity(meshes):
    v, f, _, src_faces, tgt_faces = meshes
    result = nicp(v, src_faces, v, tgt_faces)
    valid = result.valid
    np.testing.assert_allclose(result.vertices[valid], v[valid], atol=1e-3)


def test_bad_input_is_a_parameter_error(meshes):
    v, f, truth, src_faces, tgt_faces = meshes
    out_of_range = f.copy()
    out_of_range[5, 2] = len(v) + 3
    nan = v.copy()
    nan[7, 0] = np.nan
    cases = [
        (dict(source_faces=out_of_range), "indices"),
        (dict(target_faces=f[:, :2]), "triangles"),
        (dict(target_faces=f.astype(float)), "integer"),
        (dict(target_vertices=nan), "finite"),
        (dict(source_vertices=v[:, :2]), r"\(n, 3\)"),
        (dict(source_landmarks=v[:4], target_landmarks=v[:5]), "4 points"),
        (dict(source_landmarks=v[:4]), "both"),
        (dict(source_landmarks=v[:2], target_landmarks=v[:2]), "at least 3"),
        (dict(stiffness=[1.0, -1.0]), "stiffness"),
        (dict(stiffness=[1.0, 0.5], landmark_weights=[1.0]), "stages"),
        (dict(normal_angle_deg=200), "normal_angle_deg"),
        (dict(reject_mm=0), "reject_mm"),
        (dict(max_inner=0), "max_inner"),
    ]
    base = dict(source_vertices=v, source_faces=src_faces, target_vertices=truth,
                target_faces=tgt_faces)
    for change, message in cases:
        with pytest.raises(ParameterError, match=message):
            nicp(**{**base, **change})
    # A landmark in the source's hole would bind to the hole's rim: refused.
    (cx, cy), _ = SOURCE_HOLE
    in_hole = np.array([[cx, cy, v[np.argmin(np.hypot(v[:, 0] - cx, v[:, 1] - cy)), 2]]])
    ids = landmark_ids(v)[:3]
    with pytest.raises(ParameterError, match="hole"):
        nicp(**base, source_landmarks=np.vstack([v[ids], in_hole - [0, 0, 20]]),
             target_landmarks=np.vstack([truth[ids], in_hole]))
