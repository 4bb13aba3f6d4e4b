"""Mesh exports show their colours in the usual tools, and texture and colours agree.

Oracles: trimesh's PLY reader (vertex colours as it reads them), the PLY
header parsed as plain text (the standard property names Open3D and
MeshLab read), matplotlib's linear interpolation on the same triangles
(the painted texture), and the written PNG read back with OpenCV.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from d3dfacs.geometry.raster import px_to_uv
from d3dfacs.materialise.mesh_export import (export_frame, texture_colours,
                                             texture_for_vertex_colours)
from d3dfacs.testing import LK_MODEL_CHAIN, REFERENCE_CORPUS
from d3dfacs.transforms.sample_meshes import grid_topology


def ply_header(path) -> list[str]:
    data = open(path, "rb").read()
    return data[:data.index(b"end_header")].decode("ascii").splitlines()


def planted_mesh(shape=(64, 80), step=4):
    """A grid mesh in a UV image, colours, and a texture uncovered in a disc."""
    mask = np.zeros(shape, bool)
    mask[6:58, 6:74] = True
    grid_px, faces = grid_topology(mask, step, 0)
    uvs = px_to_uv(grid_px, shape)
    rng = np.random.default_rng(0)
    colours = rng.integers(30, 230, (len(grid_px), 3)).astype(np.uint8)
    texture = rng.integers(30, 230, shape + (3,)).astype(np.uint8)
    texture[grid_px[:, 1], grid_px[:, 0]] = colours  # the scan's pixels under the vertices
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    covered = (x - 40) ** 2 + (y - 30) ** 2 > 14 ** 2
    texture[~covered] = 0  # an uncovered pixel of a registered texture is black
    vertices = np.column_stack([grid_px * 0.5, np.zeros(len(grid_px))])
    return vertices, uvs, faces, grid_px, colours, texture, covered


@pytest.mark.parametrize("with_uvs", [True, False])
def test_ply_colours_are_the_vertex_colours_trimesh_reads(tmp_path, with_uvs):
    import trimesh
    vertices, uvs, faces, _, colours, _, _ = planted_mesh()
    written = export_frame(str(tmp_path / "frame"), "ply", vertices, uvs if with_uvs else None,
                           faces, colours=colours)
    mesh = trimesh.load(written[0], process=False)
    assert isinstance(mesh.visual, trimesh.visual.ColorVisuals)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], colours)
    np.testing.assert_array_equal(mesh.faces, faces)
    header = ply_header(written[0])
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    vertex = header[header.index(f"element vertex {len(vertices)}") + 1:]
    vertex = vertex[:next(i for i, line in enumerate(vertex) if line.startswith("element"))]
    assert vertex == ["property float x", "property float y", "property float z",
                      "property uchar red", "property uchar green", "property uchar blue"]


def test_ply_without_colours_keeps_its_uvs(tmp_path):
    import trimesh
    vertices, uvs, faces, *_ = planted_mesh()
    written = export_frame(str(tmp_path / "frame"), "ply", vertices, uvs, faces)
    assert "property float s" in ply_header(written[0])
    mesh = trimesh.load(written[0], process=False)
    np.testing.assert_allclose(mesh.visual.uv, uvs, atol=1e-7)


def test_raw_ply_colours_are_the_texture_at_the_vertex_uvs(tmp_path):
    import trimesh
    vertices, uvs, faces, _, _, texture, _ = planted_mesh()
    written = export_frame(str(tmp_path / "raw"), "ply", vertices, uvs, faces, faces,
                           texture=texture)
    mesh = trimesh.load(written[0], process=False)
    rows, cols = texture.shape[:2]
    px = np.rint(np.column_stack([uvs[:, 0] * cols - 0.5, (1 - uvs[:, 1]) * rows - 0.5]))
    expected = texture[px[:, 1].astype(int), px[:, 0].astype(int)]
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], expected)


def test_painted_texture_agrees_with_the_vertex_colours():
    from matplotlib.tri import LinearTriInterpolator, Triangulation
    vertices, uvs, faces, grid_px, colours, texture, covered = planted_mesh()
    painted = texture_for_vertex_colours(texture, covered, uvs, faces, colours)
    np.testing.assert_array_equal(texture_colours(painted, uvs), colours)
    # covered pixels are the scan's, untouched
    np.testing.assert_array_equal(painted[covered], texture[covered])
    # uncovered pixels are the colours interpolated linearly across the triangles
    tri = Triangulation(grid_px[:, 0].astype(float), grid_px[:, 1].astype(float), faces)
    y, x = np.nonzero(~covered)
    for channel in range(3):
        expected = LinearTriInterpolator(tri, colours[:, channel].astype(float))(x, y)
        assert not np.ma.is_masked(expected)
        assert np.abs(painted[y, x, channel] - np.asarray(expected)).max() <= 0.5 + 1e-6
    assert (painted[~covered] > 0).all()


def test_uncovered_pixels_beyond_the_mesh_take_the_nearest_painted_colour():
    vertices, uvs, faces, grid_px, colours, texture, covered = planted_mesh()
    covered[:, :3] = False  # a strip left of the mesh, uncovered
    texture[:, :3] = 0
    painted = texture_for_vertex_colours(texture, covered, uvs, faces, colours)
    np.testing.assert_array_equal(painted[:, 0], painted[:, 3])
    assert (painted[:, :3] > 0).all()


@pytest.fixture(scope="module")
def meshes_store(store_family):
    from d3dfacs.store import Store
    return store_family.store(REFERENCE_CORPUS, LK_MODEL_CHAIN[:4]), Store


def test_exported_obj_texture_has_no_black_under_filled_vertices(meshes_store, tmp_path):
    """A registered frame with filled vertices, through ``materialise``: the
    PNG sampled at each vertex's UV is its (filled) colour, never black."""
    import trimesh
    from d3dfacs.materialise import materialise
    url, Store = meshes_store
    store = Store.open(url)
    derived = store.table("derived").set_index(["sequence_id", "step"])
    prefix = derived.loc[("Joe/12", "meshes_lk"), "array_path"]
    filled = store.open_array(f"{prefix}/filled")[...]
    frame = int(filled.sum(axis=1).argmax())
    assert filled[frame].sum() > 50
    colours = store.open_array(f"{prefix}/colours")[frame]
    uvs = store.open_array(f"{prefix}/uv_grid")[...]
    for fmt in ("obj", "ply"):
        out = tmp_path / fmt
        files = materialise(url, where="12", subject="Joe", stage="meshes:lk", format=fmt,
                            out=out, progress=False)
        rows = files.manifest[files.manifest["frame_index"] == frame]
        if fmt == "obj":
            png = next(out / p for p in rows["path"] if p.endswith(".png"))
            texture = cv2.imread(str(png))[..., ::-1]
            at_vertices = texture_colours(texture, uvs)
            assert not (at_vertices[filled[frame]] == 0).all(axis=1).any()
            np.testing.assert_array_equal(at_vertices, colours)
        else:
            ply = next(out / p for p in rows["path"] if p.endswith(".ply"))
            mesh = trimesh.load(ply, process=False)
            np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], colours)
