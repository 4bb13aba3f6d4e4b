"""Exports with appearance: trimesh loads each file with its texture or colours,
and the pixels and colours are the store's."""
from __future__ import annotations

import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.materialise import materialise
from d3dfacs.geometry.raster import uv_to_px
from d3dfacs.names import DEFAULT_METHOD, meshes_step
from d3dfacs.transforms.views import open_output

SEQUENCE = "Joe/12+10"


def raw_frame(store, index):
    sequence = store.sequence(SEQUENCE)
    prefix = sequence.prefixes["raw"]
    get = lambda name: store.open_array(f"{prefix}/{name}")[...]  # noqa: E731
    vo, uo, fo = get("vertex_offsets"), get("uv_offsets"), get("face_offsets")
    return (get("vertices_mm")[vo[index]:vo[index + 1]], get("uvs")[uo[index]:uo[index + 1]],
            get("faces_v")[fo[index]:fo[index + 1]], get("faces_vt")[fo[index]:fo[index + 1]],
            store.open_array(f"{prefix}/texture")[index])


@pytest.fixture(scope="module")
def exported(pipeline_store, tmp_path_factory):
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for stage, fmt in (("raw", "obj"), ("raw", "ply"), (f"meshes:{DEFAULT_METHOD}", "obj"),
                       (f"meshes:{DEFAULT_METHOD}", "ply"), (f"meshes:{DEFAULT_METHOD}", "glb")):
        report = materialise(pipeline_store, where="12", subject="Joe", stage=stage,
                             format=fmt, out=root / f"{stage.replace(':', '_')}_{fmt}",
                             progress=False)
        out[(stage, fmt)] = report
    return out


def rows(report, step, suffix):
    manifest = report.manifest
    return manifest[(manifest["step"] == step) & manifest["path"].str.endswith(suffix)]


def test_raw_obj_loads_with_its_texture_png(exported, pipeline_store):
    import trimesh
    report = exported[("raw", "obj")]
    objs = rows(report, "raw", ".obj")
    assert len(objs) == 14 and len(rows(report, "raw", ".png")) == 14
    assert len(rows(report, "raw", ".mtl")) == 14
    for row in objs.iloc[[0, 7]].itertuples():
        vertices, uvs, faces_v, faces_vt, texture = raw_frame(pipeline_store, row.frame_index)
        mesh = trimesh.load(f"{report.out}/{row.path}", process=False, force="mesh")
        image = np.asarray(mesh.visual.material.image.convert("RGB"))
        np.testing.assert_array_equal(image, texture)            # PNG is lossless
        # Every corner keeps its position and texture coordinate (trimesh splits seams).
        assert len(mesh.faces) == len(faces_v)
        np.testing.assert_allclose(mesh.vertices[mesh.faces], vertices[faces_v], atol=6e-5)
        np.testing.assert_allclose(mesh.visual.uv[mesh.faces], uvs[faces_vt], atol=6e-7)


def expected_vertex_colours(texture, uvs, faces_v, faces_vt, n_vertices):
    """Brute force: each vertex's first face corner's vt, nearest pixel centre
    by x = s W - 1/2, y = (1 - t) H - 1/2 (schemas/conventions.md)."""
    rows_, cols = texture.shape[:2]
    first_vt = {}
    for v, t in zip(faces_v.ravel(), faces_vt.ravel()):
        first_vt.setdefault(int(v), int(t))
    colours = np.zeros((n_vertices, 3), np.uint8)
    for v, t in first_vt.items():
        s, tt = float(uvs[t][0]), float(uvs[t][1])
        x, y = int(np.rint(s * cols - 0.5)), int(np.rint((1 - tt) * rows_ - 0.5))
        colours[v] = texture[min(max(y, 0), rows_ - 1), min(max(x, 0), cols - 1)]
    return colours, first_vt


def test_raw_ply_has_texture_colours_as_vertex_colours(exported, pipeline_store):
    import trimesh
    report = exported[("raw", "ply")]
    row = rows(report, "raw", ".ply").iloc[3]
    vertices, uvs, faces_v, faces_vt, texture = raw_frame(pipeline_store, int(row.frame_index))
    mesh = trimesh.load(f"{report.out}/{row.path}", process=False, force="mesh")
    assert len(mesh.vertices) == len(vertices)
    np.testing.assert_array_equal(mesh.faces, faces_v)
    colours, first_vt = expected_vertex_colours(texture, uvs, faces_v, faces_vt, len(vertices))
    used = np.array(sorted(first_vt))
    # the colours are what trimesh shows (no s t beside them: trimesh would read a texture)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[used, :3], colours[used])
    assert "s" not in mesh.metadata["_ply_raw"]["vertex"]["data"].dtype.names


def obj_vertex_colours(path) -> np.ndarray:
    """The r g b of the file's ``v x y z r g b`` lines, parsed here."""
    rows_ = [line.split()[4:7] for line in open(path) if line.startswith("v ")]
    return np.rint(np.asarray(rows_, np.float64) * 255).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_registered_meshes_carry_their_colours_and_texture(exported, pipeline_store, fmt):
    import trimesh
    report = exported[(f"meshes:{DEFAULT_METHOD}", fmt)]
    sequence = pipeline_store.sequence(SEQUENCE)
    prefix = sequence.prefixes[f"meshes:{DEFAULT_METHOD}"]
    stored_colours = pipeline_store.open_array(f"{prefix}/colours")
    stored_vertices = pipeline_store.open_array(f"{prefix}/vertices_mm")
    uv_grid = pipeline_store.open_array(f"{prefix}/uv_grid")[...]
    global_texture = open_output(pipeline_store, sequence.prefixes[f'global:{DEFAULT_METHOD}'],
                                 "texture")
    global_mask = open_output(pipeline_store, sequence.prefixes[f'global:{DEFAULT_METHOD}'], "mask")
    faces = pipeline_store.open_array(f"{prefix}/faces")[...]
    chosen = rows(report, meshes_step(DEFAULT_METHOD), f".{fmt}")
    assert len(chosen) == 14
    for row in chosen.iloc[[0, 13]].itertuples():
        path = f"{report.out}/{row.path}"
        loaded = trimesh.load(path, process=False)
        mesh = loaded if isinstance(loaded, trimesh.Trimesh) else loaded.to_geometry()
        index = int(row.frame_index)
        colours = stored_colours[index]
        if fmt == "obj":
            # Textured with the frame's globally registered texture (uv_grid's UV space),
            # its uncovered pixels painted with the vertex colours.
            image = np.asarray(mesh.visual.material.image.convert("RGB"))
            covered = global_mask[index]
            np.testing.assert_array_equal(image[covered], global_texture[index][covered])
            px = np.rint(uv_to_px(uv_grid, image.shape[:2])).astype(int)
            np.testing.assert_array_equal(image[px[:, 1], px[:, 0]], colours)
            assert len(mesh.faces) == len(faces)   # corner by corner: trimesh drops unused v
            np.testing.assert_allclose(mesh.vertices[mesh.faces], stored_vertices[index][faces],
                                       atol=6e-5)
            np.testing.assert_allclose(mesh.visual.uv[mesh.faces], uv_grid[faces], atol=6e-7)
            np.testing.assert_array_equal(obj_vertex_colours(path), colours)
            continue
        np.testing.assert_array_equal(mesh.faces, faces)
        np.testing.assert_array_equal(mesh.vertices, stored_vertices[index])
        np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], colours)


def test_glb_needs_registered_meshes(pipeline_store, tmp_path):
    with pytest.raises(ParameterError, match="glb writes registered meshes"):
        materialise(pipeline_store, where="12", stage="raw", format="glb", out=tmp_path / "x",
                    progress=False)
    assert not (tmp_path / "x").exists()


def test_uv_convention_of_the_colour_oracle():
    # The oracle's pixel formula is conventions.md's, as uv_to_px implements it.
    uv = np.array([[0.3, 0.8], [0.0, 1.0], [0.999, 0.001]])
    px = uv_to_px(uv, (256, 320))
    np.testing.assert_allclose(px, np.stack([uv[:, 0] * 320 - 0.5, (1 - uv[:, 1]) * 256 - 0.5], 1))
