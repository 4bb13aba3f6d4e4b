"""UV-to-3D images (Step 1): exactness, seams, face counts, storage."""
import numpy as np
import pytest
import zarr

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.image3d import (check_image3d_range, encoding_candidates, fixed_point_view,
                                      image3d_array_kwargs, image3d_error_bound_mm,
                                      mask_array_kwargs, mesh_to_image3d, meshes_to_image3d,
                                      sample_image3d, uv_face_orientation)
from d3dfacs.geometry.raster import interpolate, rasterise_faces, uv_to_px

# zarr warns that numcodecs filters are outside the v3 spec; that is known.
pytestmark = pytest.mark.filterwarnings("ignore:Numcodecs codecs are not in the Zarr")


def grid_faces(n_rows, n_cols):
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(),
                  idx[1:, :-1].ravel())
    # Counter-clockwise in (s, t) when rows run up in t.
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def face_surface(uvs):
    """A head-like surface (mm) over cylindrical UVs: ellipsoid plus a nose."""
    theta = (uvs[:, 0] - 0.5) * np.deg2rad(200)
    y = (uvs[:, 1] - 0.5) * 200.0
    r = np.sqrt(1 - (y / 110) ** 2) / np.hypot(np.sin(theta) / 80, np.cos(theta) / 100)
    r += 22 * np.exp(-(theta / 0.12) ** 2 - ((y + 5) / 22) ** 2)
    return np.stack([r * np.sin(theta), y, r * np.cos(theta)], 1)


def jittered_uvs(n_rows, n_cols, jitter, seed, lo=0.02, hi=0.98):
    rng = np.random.default_rng(seed)
    ss, tt = np.meshgrid(np.linspace(lo, hi, n_cols), np.linspace(lo, hi, n_rows))
    inner = np.zeros(ss.shape, bool)
    inner[1:-1, 1:-1] = True
    ss = ss + inner * rng.uniform(-jitter, jitter, ss.shape) * (hi - lo) / (n_cols - 1)
    tt = tt + inner * rng.uniform(-jitter, jitter, tt.shape) * (hi - lo) / (n_rows - 1)
    return np.stack([ss.ravel(), tt.ravel()], 1)


def pixel_centre_uv(rows, cols, shape):
    return np.stack([(cols + 0.5) / shape[1], 1 - (rows + 0.5) / shape[0]], 1)


def test_vertices_on_pixel_centres_are_reproduced():
    shape = (96, 120)
    rows, cols = np.meshgrid(np.arange(4, 92, 6), np.arange(5, 116, 5), indexing="ij")
    rows, cols = rows[::-1], cols  # t upward: the first grid row is the image's bottom
    uvs = pixel_centre_uv(rows.ravel(), cols.ravel(), shape)
    vertices = face_surface(uvs)
    faces = grid_faces(*rows.shape)
    # Plant degenerate faces whose vertices are used by nothing else, inside
    # and outside the covered region: collinear, and collapsed to a point.
    planted_rows = np.array([[10, 20, 30], [50, 50, 50], [1, 1, 1]])
    planted_cols = np.array([[13, 13, 13], [7, 9, 11], [2, 2, 2]])
    n_old = len(uvs)
    uvs = np.concatenate([uvs, pixel_centre_uv(planted_rows.ravel(), planted_cols.ravel(),
                                               shape)])
    vertices = np.concatenate([vertices, np.full((9, 3), 500.0)])
    faces = np.concatenate([faces, n_old + np.arange(9).reshape(3, 3)])

    image = mesh_to_image3d(vertices, uvs, faces, None, shape)
    assert image.n_degenerate_faces == 3 and image.n_flipped_faces == 0
    px = np.rint(uv_to_px(uvs, shape)).astype(int)
    got = image.xyz_mm[px[:, 1], px[:, 0]]
    err = np.linalg.norm(got - vertices, axis=1)
    assert image.mask[px[:n_old, 1], px[:n_old, 0]].all()
    assert err[:n_old].max() < 1e-3
    # Every vertex used only by a degenerate face is the exception.
    assert (err > 1e-3).sum() == 9
    # The last planted face lies outside the mesh: it left the pixel empty.
    assert not image.mask[1, 2]


def test_faces_vt_and_faces_v_may_differ():
    # Same mesh with the texture coordinates stored in reverse order.
    shape = (40, 50)
    uvs = jittered_uvs(6, 7, 0.3, seed=4)
    vertices = face_surface(uvs)
    faces = grid_faces(6, 7)
    order = np.arange(len(uvs))[::-1]
    inverse = np.argsort(order)
    direct = mesh_to_image3d(vertices, uvs, faces, None, shape)
    permuted = mesh_to_image3d(vertices, uvs[order], faces, inverse[faces], shape)
    np.testing.assert_array_equal(permuted.xyz_mm, direct.xyz_mm)
    np.testing.assert_array_equal(permuted.mask, direct.mask)


def jacobian_px_to_mm(points_px, vertices, faces):
    """Per-face 3x2 Jacobian d(xyz)/d(x, y) of the piecewise-linear map."""
    p, x = points_px[faces], vertices[faces]
    edges_px = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2)  # (F, 2, 2)
    edges_mm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], axis=2)  # (F, 3, 2)
    return edges_mm @ np.linalg.inv(edges_px)


@pytest.mark.slow
def test_bilinear_sampling_between_pixels_is_within_bound():
    # Documented bound (schemas/image3d.md): at a vertex whose four
    # neighbouring pixel centres lie in its own faces, the bilinear sample
    # is within sqrt(2) px times the largest difference between those
    # faces' Jacobians (mm per px, spectral norm) of the vertex.
    shape = (128, 160)
    uvs = jittered_uvs(24, 30, 0.25, seed=5)
    vertices = face_surface(uvs)
    faces = grid_faces(24, 30)
    image = mesh_to_image3d(vertices, uvs, faces, None, shape)
    points = uv_to_px(uvs, shape)
    sampled, weight = sample_image3d(image.xyz_mm, image.mask, points)
    err = np.linalg.norm(sampled - vertices, axis=1)
    jac = jacobian_px_to_mm(points, vertices, faces)
    n_checked = 0
    for v in np.flatnonzero(weight == 1.0):
        own = np.flatnonzero((faces == v).any(axis=1))
        x0, y0 = np.floor(points[v]).astype(int)
        around = image.face_index[[y0, y0, y0 + 1, y0 + 1], [x0, x0 + 1, x0, x0 + 1]]
        if not np.isin(around, own).all():
            continue
        spread = max(np.linalg.norm(jac[i] - jac[j], 2) for i in own for j in own)
        assert err[v] <= np.sqrt(2) * spread + 1e-4, v
        n_checked += 1
    n_interior = 22 * 28
    assert n_checked >= 0.95 * n_interior
    # And the numbers schemas/image3d.md quotes at this coarse size (about
    # 1.9 mm per pixel across the face; measured median 0.057, max 1.10 mm).
    full = weight == 1.0
    assert np.median(err[full]) < 0.1 and err[full].max() < 1.5


def test_sampling_near_the_boundary_ignores_the_fill():
    shape = (20, 20)
    uvs = pixel_centre_uv(np.array([15, 15, 5, 5]), np.array([5, 15, 15, 5]), shape)
    vertices = np.array([[0, 0, 100.0], [10, 0, 100], [10, 10, 100], [0, 10, 100]])
    image = mesh_to_image3d(vertices, uvs, [[0, 1, 2], [0, 2, 3]], None, shape)
    # Half a pixel outside the square: two of four neighbours are empty.
    sampled, weight = sample_image3d(image.xyz_mm, image.mask, [[4.5, 10.0], [0.0, 0.0]])
    assert weight[0] == pytest.approx(0.5) and sampled[0, 2] == pytest.approx(100.0)
    assert weight[1] == 0 and np.isnan(sampled[1]).all()


def test_planar_mesh_gives_the_plane():
    shape = (64, 80)
    uvs = jittered_uvs(8, 9, 0.4, seed=6)
    # Positions on the plane n.x = d, with a non-affine parameterisation.
    s, t = uvs[:, 0], uvs[:, 1]
    u_mm, w_mm = 150 * s ** 2 - 60, 90 * np.sin(2 * t) - 40
    e1, e2 = np.array([0.6, 0.0, 0.8]), np.array([0.0, 1.0, 0.0])
    origin = np.array([3.0, -20.0, 95.0])
    vertices = origin + u_mm[:, None] * e1 + w_mm[:, None] * e2
    normal = np.cross(e1, e2)
    image = mesh_to_image3d(vertices, uvs, grid_faces(8, 9), None, shape)
    xyz = image.xyz_mm[image.mask].astype(np.float64)
    residual = np.abs(xyz @ normal - origin @ normal)
    # float32 rounding of each coordinate: half an ulp of ~|x| per axis.
    assert residual.max() <= 3 * np.spacing(np.float32(np.abs(vertices).max()))
    assert image.coverage > 0.85


def test_affine_mesh_gives_the_affine_function_at_pixel_centres():
    shape = (64, 80)
    uvs = jittered_uvs(7, 8, 0.4, seed=8)
    A = np.array([[120.0, 10.0], [-5.0, 200.0], [30.0, -40.0]])
    b = np.array([-60.0, -100.0, 80.0])
    image = mesh_to_image3d(uvs @ A.T + b, uvs, grid_faces(7, 8), None, shape)
    rows, cols = np.nonzero(image.mask)
    expected = pixel_centre_uv(rows, cols, shape) @ A.T + b
    err = np.abs(image.xyz_mm[rows, cols] - expected)
    assert err.max() <= 2 * np.spacing(np.float32(np.abs(expected).max()))
    assert not image.xyz_mm[~image.mask].any()


def cylinder(n_rows, n_cols, radius_mm=100.0):
    """A closed cylinder: the seam column has one vertex and two vt (s=0, s=1)."""
    theta = np.arange(n_cols) * 2 * np.pi / n_cols
    heights = np.linspace(-80, 80, n_rows)
    th, hh = np.meshgrid(theta, heights)
    vertices = np.stack([radius_mm * np.sin(th), hh, radius_mm * np.cos(th)], -1).reshape(-1, 3)
    s = np.arange(n_cols + 1) / n_cols  # the last column repeats s=0 as s=1
    t = np.linspace(0.1, 0.9, n_rows)
    ss, tt = np.meshgrid(s, t)
    uvs = np.stack([ss.ravel(), tt.ravel()], 1)
    faces_vt = grid_faces(n_rows, n_cols + 1)
    v_of_vt = (np.arange(n_rows)[:, None] * n_cols + np.arange(n_cols + 1) % n_cols).ravel()
    return vertices, uvs, v_of_vt[faces_vt], faces_vt


def test_seam_has_no_gap_and_is_continuous():
    shape = (60, 90)
    vertices, uvs, faces_v, faces_vt = cylinder(7, 12)
    image = mesh_to_image3d(vertices, uvs, faces_v, faces_vt, shape)
    band = image.mask.any(axis=1)
    # s in [0, 1] spans every pixel centre: every column of the band is full.
    assert image.mask[band].all() and band.sum() == 48
    xyz = image.xyz_mm[band].astype(np.float64)
    step = np.linalg.norm(np.diff(xyz, axis=1), axis=2)
    wrap = np.linalg.norm(xyz[:, 0] - xyz[:, -1], axis=1)
    # Crossing the seam (last column to first) is one ordinary step.
    assert wrap.max() <= step.max() * 1.01
    assert wrap.min() >= step.min() * 0.99
    # The points are on the cylinder (chords of it), so inside radius 100.
    radius = np.hypot(xyz[..., 0], xyz[..., 2])
    assert radius.max() <= 100.0 + 1e-3 and radius.min() > 100 * np.cos(np.pi / 12) - 1e-3


def test_seam_with_coincident_vt_has_no_gap():
    # A "pod seam" inside the image: the middle column of vertices has two
    # vt at the same UV, one per side, as when two scanner pods' textures meet.
    shape = (50, 64)
    n_rows, n_cols = 6, 9
    uvs = jittered_uvs(n_rows, n_cols, 0.0, seed=0)
    vertices = face_surface(uvs)
    faces = grid_faces(n_rows, n_cols)
    seam_col = 4
    seam_vt = np.arange(n_rows) * n_cols + seam_col
    dup = len(uvs) + np.arange(n_rows)
    uvs2 = np.concatenate([uvs, uvs[seam_vt]])
    faces_vt = faces.copy()
    right = (faces % n_cols >= seam_col).all(axis=1)  # faces right of the seam
    for old, new in zip(seam_vt, dup):
        faces_vt[right & (faces == old).any(axis=1)] = np.where(
            faces[right & (faces == old).any(axis=1)] == old, new,
            faces[right & (faces == old).any(axis=1)])
    split = mesh_to_image3d(vertices, uvs2, faces, faces_vt, shape)
    whole = mesh_to_image3d(vertices, uvs, faces, None, shape)
    assert split.n_degenerate_faces == 0 and split.n_flipped_faces == 0
    np.testing.assert_array_equal(split.mask, whole.mask)
    np.testing.assert_allclose(split.xyz_mm, whole.xyz_mm, atol=1e-4)


def test_degenerate_and_flipped_faces_are_counted():
    shape = (48, 60)
    uvs = jittered_uvs(6, 8, 0.3, seed=9)
    vertices = face_surface(uvs)
    faces = grid_faces(6, 8)
    reference = mesh_to_image3d(vertices, uvs, faces, None, shape)
    assert (reference.n_degenerate_faces, reference.n_flipped_faces) == (0, 0)
    # Flip 5 faces (reverse their winding in both index arrays): counted,
    # and still rasterised, so the image does not change.
    flipped = faces.copy()
    flipped[[1, 7, 20, 33, 60]] = flipped[[1, 7, 20, 33, 60], ::-1]
    image = mesh_to_image3d(vertices, uvs, flipped, None, shape)
    assert (image.n_degenerate_faces, image.n_flipped_faces) == (0, 5)
    np.testing.assert_array_equal(image.mask, reference.mask)
    np.testing.assert_allclose(image.xyz_mm, reference.xyz_mm, atol=1e-4)
    # The majority defines "right": the mirror image mesh has the same count.
    mirrored = mesh_to_image3d(vertices, uvs, flipped[:, ::-1], None, shape)
    assert mirrored.n_flipped_faces == 5
    # Degenerate: two repeated corners, and three collinear UVs.
    uvs_line = np.concatenate([uvs, [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]]])
    vertices_line = np.concatenate([vertices, np.zeros((3, 3))])
    n = len(uvs)
    extra = np.array([[0, 0, 1], [n, n + 1, n + 2], [5, 9, 5]])
    image = mesh_to_image3d(vertices_line, uvs_line, np.concatenate([faces, extra]), None,
                            shape)
    assert (image.n_degenerate_faces, image.n_flipped_faces) == (3, 0)
    np.testing.assert_array_equal(image.mask, reference.mask)
    winding = uv_face_orientation(uvs_line, np.concatenate([flipped, extra]), shape)
    assert (winding == 0).sum() == 3 and (winding == -1).sum() == 5


def test_image3d_equals_two_pass_rasteriser():
    shape = (64, 80)
    uvs = jittered_uvs(9, 10, 0.3, seed=10)
    vertices = face_surface(uvs)
    faces = grid_faces(9, 10)
    image = mesh_to_image3d(vertices, uvs, faces, None, shape)
    face_index, bary = rasterise_faces(uv_to_px(uvs, shape), faces, shape)
    np.testing.assert_array_equal(image.face_index, face_index)
    np.testing.assert_array_equal(image.xyz_mm, interpolate(face_index, bary, faces, vertices))
    assert image.coverage == pytest.approx((face_index >= 0).mean())


def test_threaded_frames_equal_serial():
    shape = (40, 48)
    frames = []
    for seed in range(4):
        uvs = jittered_uvs(6, 7, 0.3, seed=seed)
        frames.append((face_surface(uvs) + seed, uvs, grid_faces(6, 7), None))
    serial = meshes_to_image3d(frames, shape)
    threaded = meshes_to_image3d(frames, shape, n_threads=2)
    for a, b in zip(serial, threaded):
        np.testing.assert_array_equal(a.xyz_mm, b.xyz_mm)
    assert serial[3].xyz_mm[serial[3].mask].mean() != serial[0].xyz_mm[serial[0].mask].mean()


def test_bad_inputs_raise():
    uvs = np.array([[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]])
    vertices = np.zeros((3, 3))
    with pytest.raises(ParameterError, match="vertices_mm"):
        mesh_to_image3d(np.zeros((3, 2)), uvs, [[0, 1, 2]], None, (8, 8))
    with pytest.raises(ParameterError, match="faces_vt"):
        mesh_to_image3d(vertices, uvs, [[0, 1, 2]], [[0, 1, 2], [0, 1, 2]], (8, 8))
    with pytest.raises(ParameterError, match="faces_attr"):
        mesh_to_image3d(vertices, uvs, [[0, 1, 3]], [[0, 1, 2]], (8, 8))


# --- storage -------------------------------------------------------------------

def stored_face_frames(shape, n_frames=2):
    frames = []
    for seed in range(n_frames):
        uvs = jittered_uvs(20, 24, 0.25, seed=seed)
        frames.append(mesh_to_image3d(face_surface(uvs), uvs, grid_faces(20, 24), None,
                                      shape).xyz_mm)
    return np.stack(frames)


@pytest.mark.parametrize("precision_mm", [0.01, 0.05])
def test_default_encoding_round_trip_within_bound(tmp_path, precision_mm):
    shape = (64, 80)
    frames = stored_face_frames(shape)
    # The extremes of the int16 range.
    frames[0, 10, 10:14] = [[327.0, -327.0, 327.0], [-327.0, 327.0, -327.0],
                            [327.0, 327.0, 327.0], [-327.0, -327.0, -327.0]]
    if precision_mm == 0.01:
        check_image3d_range(frames, precision_mm)
    kwargs = image3d_array_kwargs(precision_mm, frames.shape)
    array = fixed_point_view(zarr.create_array(tmp_path / "i3d", shape=frames.shape, **kwargs))
    array[:] = frames
    back = fixed_point_view(zarr.open_array(tmp_path / "i3d"))[:]
    err = np.abs(back - frames)
    bound = image3d_error_bound_mm(precision_mm)
    assert err.max() <= bound
    assert err.max() > 0.4 * precision_mm  # it really is quantised
    assert back.dtype == np.float32
    assert zarr.open_array(tmp_path / "i3d").metadata.dimension_names == (
        "frame", "v", "u", "xyz")
    assert (back[frames == 0] == 0).all()


def test_lossless_encodings_are_exact(tmp_path):
    shape = (32, 40)
    frames = stored_face_frames(shape)
    for i, precision in enumerate([None, 0]):
        array = zarr.create_array(tmp_path / f"a{i}", shape=frames.shape,
                                  **image3d_array_kwargs(precision, shape))
        array[:] = frames
        np.testing.assert_array_equal(array[:], frames)
    for name, kwargs in encoding_candidates(shape).items():
        array = fixed_point_view(zarr.create_array(tmp_path / name, shape=frames.shape,
                                                   **kwargs))
        array[:] = frames
        err = np.abs(array[:] - frames).max()
        limit = (0.0 if name.startswith("float32") else
                 image3d_error_bound_mm(0.01) if name.startswith("int16") else 0.07)
        assert err <= limit, name


def test_out_of_range_values_raise_or_fit_with_an_offset(tmp_path):
    xyz = np.zeros((1, 4, 5, 3), np.float32)
    xyz[0, 2, 3, 1] = 400.0
    with pytest.raises(ParameterError, match=r"xyz_mm\[0, 2, 3, 1\].*327\.67"):
        check_image3d_range(xyz)
    check_image3d_range(xyz, offset_mm=300.0)  # 100 +- 327.67 ... 627.67
    check_image3d_range(xyz, precision_mm=0.02)
    xyz[0, 0, 0, 0] = np.nan
    with pytest.raises(ParameterError, match="finite"):
        check_image3d_range(xyz, precision_mm=None)
    xyz[0, 0, 0, 0] = 0
    array = fixed_point_view(zarr.create_array(
        tmp_path / "off", shape=xyz.shape, **image3d_array_kwargs(0.01, xyz.shape, offset_mm=300.0)))
    array[:] = xyz
    assert abs(array[0, 2, 3, 1] - 400.0) <= image3d_error_bound_mm(0.01, 700)


def test_mask_kwargs_round_trip(tmp_path):
    mask = np.random.default_rng(0).random((2, 16, 20)) > 0.3
    array = zarr.create_array(tmp_path / "m", shape=mask.shape, dtype="bool",
                              **mask_array_kwargs(mask.shape[1:]))
    array[:] = mask
    np.testing.assert_array_equal(array[:], mask)


def test_fixed_point_is_bit_identical_to_numcodecs_and_uses_only_spec_codecs(tmp_path):
    """Inside the storable range (``offset +- 32767`` steps) the int16 +
    CF-attribute encoding reads back exactly what numcodecs'
    FixedScaleOffset (the codec earlier stores used) reads back, and its
    metadata names only Zarr v3 specification codecs. Outside it a write is
    refused before anything is stored: the cast would be undefined
    behaviour, its code different from one machine to the next."""
    from numcodecs import FixedScaleOffset
    from d3dfacs.geometry.raster import FixedPointRangeError
    for offset in (0.0, 12.5):
        frames = stored_face_frames((32, 40))
        # The two ends of the range and a value between two steps.
        frames[0, 3, 4] = [offset - 327.67, 0.004999, offset + 327.66]
        codec = FixedScaleOffset(offset=offset, scale=1.0 / 0.01, dtype="<f4", astype="<i2")
        expected = codec.decode(codec.encode(frames)).reshape(frames.shape)
        array = fixed_point_view(zarr.create_array(
            tmp_path / f"o{offset}", shape=frames.shape,
            **image3d_array_kwargs(0.01, frames.shape, offset_mm=offset)))
        array[:] = frames
        np.testing.assert_array_equal(array[:], expected)
        meta = zarr.open_array(tmp_path / f"o{offset}").metadata.to_dict()
        assert {c["name"] for c in meta["codecs"]} <= {"transpose", "bytes", "blosc"}
        assert meta["attributes"]["scale_factor"] == 0.01
        assert meta["attributes"]["add_offset"] == offset
        # -327.0 mm at offset 12.5 is code -33950 (the value of the failing
        # test at 7ddda64); 0.5 steps past either end; NaN.
        for bad in (-327.0 if offset else -327.68, offset + 327.68, np.nan):
            planted = frames.copy()
            planted[1, 5, 6, 2] = bad
            with pytest.raises(FixedPointRangeError, match=r"o%s\[1, 5, 6, 2\]" % offset):
                array[:] = planted
            np.testing.assert_array_equal(array[:], expected)  # nothing written
