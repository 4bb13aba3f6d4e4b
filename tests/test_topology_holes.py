"""Step 4's grid topology is one disc: one connected surface, one boundary loop.

The oracle counts boundary loops from the faces alone (edges used by one
face, their connected components, every boundary vertex of degree 2), and
trimesh's ``outline()`` counts them again; neither looks at the mask.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from d3dfacs.transforms.sample_meshes import grid_topology


def boundary_loops(faces: np.ndarray) -> tuple[int, int]:
    """(number of boundary loops, number of connected face pieces), from faces only."""
    faces = np.asarray(faces, np.int64)
    n = int(faces.max()) + 1
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = unique[counts == 1]
    assert counts.max() <= 2, "non-manifold edge"
    degree = np.bincount(boundary.ravel(), minlength=n)
    assert set(np.unique(degree[degree > 0])) <= {2}, "a boundary vertex is pinched"
    graph = sparse.coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])),
                              shape=(n, n))
    _, labels = csgraph.connected_components(graph, directed=False)
    loops = len(np.unique(labels[degree > 0]))
    mesh_graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                                   shape=(n, n))
    pieces, _ = csgraph.connected_components(mesh_graph, directed=False)
    return loops, pieces


def holed_face_mask(rows=240, cols=200) -> np.ndarray:
    """An elliptical face with three scan holes, a notch at its edge and a stray island."""
    y, x = np.mgrid[0:rows, 0:cols]
    mask = ((x - 100) / 80.0) ** 2 + ((y - 120) / 100.0) ** 2 < 1
    for cx, cy, r in ((70, 90, 9), (130, 90, 7), (100, 160, 12)):
        mask &= (x - cx) ** 2 + (y - cy) ** 2 > r ** 2
    mask &= ~((np.abs(x - 100) < 6) & (y < 40))  # a notch open to the outside
    mask |= (x - 190) ** 2 + (y - 10) ** 2 < 36  # an island apart from the face
    return mask


def naive_grid_faces(mask: np.ndarray, step: int) -> np.ndarray:
    """Faces of every grid cell whose corners are in ``mask`` (no filling): the baseline."""
    keep = mask[::step, ::step]
    index = np.full(keep.shape, -1)
    index[keep] = np.arange(keep.sum())
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    return np.concatenate([np.stack([a[full], c[full], b[full]], 1),
                           np.stack([b[full], c[full], d[full]], 1)])


def test_the_oracle_counts_the_holes_of_a_naive_grid():
    """Without the fill, the planted mask's three holes are three more loops
    (and the island one more piece): the counter can fail."""
    loops, pieces = boundary_loops(naive_grid_faces(holed_face_mask(), 4))
    assert (loops, pieces) == (5, 2)


@pytest.mark.parametrize("step, margin", [(4, 0), (4, 6), (3, 10), (7, 2)])
def test_topology_of_a_holed_mask_has_one_boundary_loop(step, margin):
    import trimesh
    grid_px, faces = grid_topology(holed_face_mask(), step, margin)
    assert boundary_loops(faces) == (1, 1)
    mesh = trimesh.Trimesh(np.column_stack([grid_px, np.zeros(len(grid_px))]), faces,
                           process=False)
    assert len(mesh.outline().entities) == 1
    assert len(mesh.split(only_watertight=False)) == 1
    # every vertex is used, and the holes are covered by vertices now
    assert np.array_equal(np.unique(faces), np.arange(len(grid_px)))
    for cx, cy in ((70, 90), (130, 90), (100, 160)):
        assert np.min(np.abs(grid_px - [cx, cy]).max(axis=1)) <= step


def test_a_gap_touching_the_outside_at_a_corner_only_is_filled():
    """Missing grid points on a diagonal kill 2x2 blocks of cells that touch
    corner to corner, down to the outer corner cell: a gap reaching the
    outside only through corners, whose naive mesh is pinched there (a
    boundary vertex of degree 4). The topology fills it."""
    mask = np.ones((21, 21), bool)
    for k in (0, 2, 4, 6):
        mask[k, k] = False
    with pytest.raises(AssertionError, match="pinched"):
        boundary_loops(naive_grid_faces(mask, 1))
    grid_px, faces = grid_topology(mask, 1, 0)
    assert boundary_loops(faces) == (1, 1)


def test_topology_vertices_keep_row_major_order_and_the_step():
    grid_px, faces = grid_topology(holed_face_mask(), 4, 3)
    order = np.lexsort((grid_px[:, 0], grid_px[:, 1]))
    assert np.array_equal(order, np.arange(len(grid_px)))
    assert not (grid_px % 4).any()
    # counter-clockwise in the image seen from the camera: positive area with y down
    p = grid_px[faces].astype(float)
    cross = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
             - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    assert (cross > 0).all() or (cross < 0).all()


# -- the per-frame fill ---------------------------------------------------------------

def _planted_frame(step=4):
    """A disc-topology grid, and a disc of its interior vertices uncovered."""
    grid_px, faces = grid_topology(holed_face_mask(), step, 4)
    x, y = grid_px[:, 0].astype(float), grid_px[:, 1].astype(float)
    covered = (x - 100) ** 2 + (y - 120) ** 2 > 22.0 ** 2
    return grid_px, faces, x, y, covered


def _error_mm(filled, truth, covered):
    return np.abs(filled - truth)[~covered].max()


def test_membrane_fill_reproduces_a_plane_and_nearest_does_not():
    from d3dfacs.geometry.fill import MeshFill
    from d3dfacs.transforms.sample_meshes import nearest_covered_vertices
    grid_px, faces, x, y, covered = _planted_frame()
    plane = np.column_stack([0.3 * x, 0.25 * y + 0.01 * x, 5.0 + 0.1 * x - 0.2 * y])
    assert (~covered).sum() > 50
    guess = np.where(covered[:, None], plane, np.nan)
    membrane = MeshFill(faces, len(grid_px)).fill(guess, covered, order=1)
    assert _error_mm(membrane, plane, covered) < 1e-6
    np.testing.assert_array_equal(membrane[covered], plane[covered])
    near = nearest_covered_vertices(grid_px, 4, covered, (240, 200))
    assert _error_mm(plane[near], plane, covered) > 1.0


def test_biharmonic_fill_reproduces_a_quadratic_the_membrane_does_not():
    from d3dfacs.geometry.fill import MeshFill
    from d3dfacs.transforms.sample_meshes import nearest_covered_vertices
    grid_px, faces, x, y, covered = _planted_frame()
    height = 0.004 * (x - 90) ** 2 + 0.003 * (y - 130) ** 2 - 0.002 * (x - 90) * (y - 130)
    surface = np.column_stack([0.3 * x, 0.3 * y, height])
    smooth = MeshFill(faces, len(grid_px))
    biharmonic = smooth.fill(surface, covered, order=2)
    assert _error_mm(biharmonic, surface, covered) < 1e-6
    assert _error_mm(smooth.fill(surface, covered, order=1), surface, covered) > 0.1
    near = nearest_covered_vertices(grid_px, 4, covered, (240, 200))
    assert _error_mm(surface[near], surface, covered) > 0.1


def test_fill_frame_marks_nothing_it_does_not_fill_and_keeps_colours_in_range():
    from d3dfacs.geometry.fill import MeshFill
    from d3dfacs.transforms.sample_meshes import fill_frame
    grid_px, faces, x, y, covered = _planted_frame()
    rng = np.random.default_rng(3)
    texture = rng.integers(40, 200, (len(grid_px), 3)).astype(np.uint8)
    texture[~covered] = 0  # what an uncovered pixel holds: never shows through
    image3d = np.column_stack([x, y, np.full(len(x), np.nan)])
    image3d[covered, 2] = 0.5 * x[covered]
    positions, colours = fill_frame(MeshFill(faces, len(grid_px)),
                                    {"mask": covered, "image3d": image3d, "texture": texture})
    np.testing.assert_array_equal(colours[covered], texture[covered])
    assert colours.dtype == np.uint8 and colours[~covered].min() >= 40
    assert colours[~covered].max() < 200
    assert np.isfinite(positions).all()
    np.testing.assert_allclose(positions[~covered, 2], 0.5 * x[~covered], atol=1e-6)


def test_fill_refuses_a_piece_without_known_vertices():
    from d3dfacs.errors import ParameterError
    from d3dfacs.geometry.fill import MeshFill
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    known = np.array([True, True, False, False, False, False])
    with pytest.raises(ParameterError, match="no known vertex"):
        MeshFill(faces, 6).fill(np.zeros((6, 3)), known)
    filled = MeshFill(faces, 6).fill(np.arange(6.0), np.array([1, 0, 0, 1, 0, 0], bool))
    np.testing.assert_allclose(filled, [0, 0, 0, 3, 3, 3])
