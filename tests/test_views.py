"""Compact warps and the renderings computed from them on read.

Oracles: planted analytic fields (the codec's bound is analytic:
``max(tolerance, step / 2)`` per component); the arrays the previous layout
stored (``cache_views=true`` writes them from the exact warps), against which
a view may differ only as far as the warp bound moves a bilinear sample
(position error times the source's local grey-level slope, plus rounding).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.raster import FixedPointRangeError
from d3dfacs.registration import warp_codec as wc
from d3dfacs.transforms.views import (RENDERINGS, WARP_FIELD, Renderings, open_output,
                                      view_names)

BOUND_PX = wc.error_bound_px()
# cv2.remap rounds each sample position to 1/32 px: a view and the cache may
# each be 1/64 px off in x and y besides the warp's own error.
POSITION_PX = BOUND_PX + 2 / 64


def _grid(rows, cols):
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float64)
    return x, y


def _planted(rows, cols, seed):
    """Sums of sinusoids and gaussians (wavelengths >= 60 px, widths >= 20 px)
    plus a 6 px jump along a line and a kink: what the registrations make."""
    rng = np.random.default_rng(seed)
    x, y = _grid(rows, cols)
    d = np.zeros((rows, cols, 2))
    for k in range(2):
        for _ in range(3):
            wavelength, phase, amp = rng.uniform(60, 200), rng.uniform(0, 6.3), rng.uniform(1, 8)
            angle = rng.uniform(0, np.pi)
            d[..., k] += amp * np.sin(2 * np.pi * (x * np.cos(angle) + y * np.sin(angle))
                                      / wavelength + phase)
        cx, cy, width = rng.uniform(0, cols), rng.uniform(0, rows), rng.uniform(20, 60)
        d[..., k] += rng.uniform(-10, 10) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / width ** 2)
    d[..., 0] += np.where(x > 0.4 * cols + 0.2 * y, 6.0, 0.0)
    d[..., 1] += 0.05 * np.abs(y - rows / 2)
    return (np.stack([x, y], -1) + d).astype(np.float32)


def _clamped(warp):
    rows, cols = warp.shape[:2]
    return np.stack([np.clip(warp[..., 0], -wc.MARGIN_PX, cols - 1 + wc.MARGIN_PX),
                     np.clip(warp[..., 1], -wc.MARGIN_PX, rows - 1 + wc.MARGIN_PX)], -1)


@pytest.mark.parametrize("shape,factor,seed", [((128, 160), 9, 0), ((251, 333), 5, 1),
                                               ((96, 97), 1, 2), ((300, 220), 15, 3)])
def test_decode_encode_within_bound_on_planted_fields(shape, factor, seed):
    warp = _planted(*shape, seed)
    nodes, residual = wc.encode_warp(warp, factor)
    decoded = wc.decode_warp(nodes, residual, shape, factor)
    assert decoded.dtype == np.float32 and decoded.shape == warp.shape
    error = np.abs(decoded - _clamped(warp))
    assert error.max() <= BOUND_PX + 1e-4
    assert BOUND_PX == 1 / 16
    # Stored as int16 codes; the residual only where the coarse part misses.
    assert nodes.dtype == residual.dtype == np.int16
    assert nodes.shape == (wc.node_count(shape[0], factor), wc.node_count(shape[1], factor), 2)


def test_a_smooth_field_needs_no_residual():
    # Linear interpolation between nodes h apart misses a field by at most
    # h^2/8 max|f''|; here that is 0.005 px, far inside the tolerance.
    rows, cols, factor = 200, 240, 9
    x, y = _grid(rows, cols)
    wavelength, amp = 400.0, 2.0                    # max|f''| = amp (2 pi / L)^2
    assert factor ** 2 / 8 * amp * (2 * np.pi / wavelength) ** 2 < wc.DEFAULT_TOLERANCE_PX / 10
    warp = np.stack([x + amp * np.sin(2 * np.pi * y / wavelength),
                     y + amp * np.cos(2 * np.pi * x / wavelength)], -1).astype(np.float32)
    nodes, residual = wc.encode_warp(warp, factor)
    assert not residual.any()
    assert np.abs(wc.decode_warp(nodes, None, (rows, cols), factor) - warp).max() <= BOUND_PX


def test_identity_is_all_zero_codes():
    x, y = _grid(50, 70)
    nodes, residual = wc.encode_warp(np.stack([x, y], -1), 7)
    assert not nodes.any() and not residual.any()


def test_codec_rejects_bad_input():
    with pytest.raises(ParameterError, match="non-finite"):
        wc.encode_warp(np.full((8, 8, 2), np.nan, np.float32))
    with pytest.raises(ParameterError, match="odd"):
        wc.encode_warp(np.zeros((8, 8, 2), np.float32), factor=4)
    nodes, residual = wc.encode_warp(np.zeros((20, 20, 2), np.float32), 5)
    with pytest.raises(ParameterError, match="do not encode"):
        wc.decode_warp(nodes, residual, (40, 20), 5)


# -- views against the cache --------------------------------------------------------

@pytest.fixture(scope="module")
def views_store(tiny_corpus_factory, tmp_path_factory):
    """Two tiny sequences: rasterised, aam_tps and register_global with
    ``cache_views=true`` (the renderings stored from the exact warps)."""
    from d3dfacs.ingest.ingest_raw import ingest
    from d3dfacs.store import Store
    from d3dfacs.transforms import run
    corpus = tiny_corpus_factory(subjects=1, sequences=2, n_frames=6)
    url = tmp_path_factory.mktemp("views") / "store"
    ingest(corpus, url, with_groundtruth=True, workers=1, progress=False)
    store = Store.open(url, mode="r+")
    for step, params in (("rasterise", {}), ("aam_tps", {"cache_views": True}),
                         ("register_global", {"method": "aam_tps", "cache_views": True})):
        report = run(store, step, params=params, executor="serial", progress=False)
        assert not report.failed and report.computed, (step, report.failed)
    return store


def _prefixes(store, step):
    derived = store.table("derived")
    return list(derived[derived["step"] == step]["array_path"])


def _slope(image: np.ndarray, covered: np.ndarray):
    """Per source pixel: the largest grey step between neighbours in the 4x4
    window a bilinear sample near it reads, and whether all 16 are covered."""
    image = np.asarray(image, np.float64)
    if image.ndim == 2:
        image = image[..., None]
    steps = np.zeros(image.shape[:2])
    for axis in (0, 1):
        step = np.abs(np.diff(image, axis=axis)).max(axis=-1)
        steps = np.maximum(steps, np.pad(step, [(0, 1), (0, 0)] if axis == 0 else
                                         [(0, 0), (0, 1)]))
    window = dict(size=4, origin=-1, mode="nearest")
    return ndimage.maximum_filter(steps, **window), ndimage.minimum_filter(covered, **window)


def _at(values, warp):
    """``values`` at the pixel whose 2x2 cell holds each warp position."""
    rows, cols = values.shape[:2]
    c = np.clip(np.floor(warp[..., 0]).astype(int), 0, cols - 1)
    r = np.clip(np.floor(warp[..., 1]).astype(int), 0, rows - 1)
    inside = (warp[..., 0] >= 1) & (warp[..., 1] >= 1) & (warp[..., 0] < cols - 2) & \
        (warp[..., 1] < rows - 2)
    return values[r, c], inside


@pytest.mark.parametrize("step", ["aam_tps", "global_aam_tps"])
def test_views_equal_the_cached_arrays_within_the_bound(views_store, step):
    store = views_store
    grey_within_1 = []
    for prefix in _prefixes(store, step):
        views = Renderings(store, prefix, store.open_array(f"{prefix}/{WARP_FIELD}"))
        cached = {n: store.open_array(f"{prefix}/{n}") for n in RENDERINGS}
        sources = {n: store.open_array(p) for n, p in views.sources.items()}
        for i in range(views.n_frames):
            exact = cached["warp"][i]
            assert np.abs(views.frame(i, "warp") - _clamped(exact)).max() <= BOUND_PX + 1e-4
            both = cached["mask"][i] & views.frame(i, "mask")
            # The mask may differ only where a sample's covered weight is
            # within the position error of the 0.5 threshold: rare.
            assert (cached["mask"][i] != views.frame(i, "mask")).mean() < 0.01
            for name, rounding in (("texture", 1.0), ("image3d", 1e-4)):
                slope, full = _slope(sources[name][i], sources["mask"][i])
                slope_at, inside = _at(slope, exact)
                full_at, _ = _at(full, exact)
                plain = both & inside & full_at  # plain bilinear there, all 16 covered
                diff = np.abs(views.frame(i, name).astype(np.float64)
                              - cached[name][i].astype(np.float64)).max(axis=-1)
                limit = rounding + 2 * POSITION_PX * slope_at
                assert np.all(diff[plain] <= limit[plain] + 1e-3), (prefix, i, name)
                if name == "texture":
                    grey_within_1.append(np.mean(diff[both] <= 1))
    # Most of a face is far from sharp edges: within 1 grey level there.
    assert np.mean(grey_within_1) > 0.95


def test_open_output_prefers_stored_arrays(views_store):
    store = views_store
    prefix = _prefixes(store, "aam_tps")[0]
    # Stored (cache_views): the stored array, not a view.
    assert view_names(store, prefix) == []
    assert type(open_output(store, prefix, "texture")).__name__ != "RenderedArray"


def test_a_view_reads_like_an_array(views_store):
    store = views_store
    prefix = _prefixes(store, "aam_tps")[0]
    views = Renderings(store, prefix, store.open_array(f"{prefix}/{WARP_FIELD}"))
    texture = views.array("texture")
    n, rows, cols = views.n_frames, views.rows, views.cols
    assert texture.shape == (n, rows, cols, 3) and texture.dtype == np.uint8
    whole = texture[...]
    assert whole.shape == texture.shape
    np.testing.assert_array_equal(texture[2], whole[2])
    np.testing.assert_array_equal(texture[-1], whole[-1])
    np.testing.assert_array_equal(texture[1:4], whole[1:4])
    np.testing.assert_array_equal(texture[..., 0], whole[..., 0])
    np.testing.assert_array_equal(texture[3, 5:9, :, 1], whole[3, 5:9, :, 1])
    np.testing.assert_array_equal(np.asarray(views.array("mask")), views.array("mask")[...])
    with pytest.raises(IndexError):
        texture[n]


def test_default_layout_stores_no_renderings_and_reads_views(views_store, tmp_path):
    """Without the cache: no renderings stored, the same data read, and
    materialise writes from views what it writes from the cache."""
    from d3dfacs.materialise.subset import materialise
    from d3dfacs.store import Store
    from d3dfacs.transforms import run
    store = views_store
    cached_npz = tmp_path / "cached"
    materialise(store, stage="registered:aam_tps", out=cached_npz, format="npz",
                progress=False)
    writable = Store.open(store.url, mode="r+")
    report = run(writable, "aam_tps", executor="serial", progress=False)
    assert report.computed and not report.failed
    store.refresh()
    prefix = _prefixes(store, "aam_tps")[0]
    stored = {name for name, _ in store.zarr_root[prefix].arrays()}
    assert not stored & set(RENDERINGS) and {WARP_FIELD, "warp_residual"} <= stored
    assert view_names(store, prefix) == list(RENDERINGS)

    viewed_npz = tmp_path / "viewed"
    materialise(store, stage="registered:aam_tps", out=viewed_npz, format="npz",
                progress=False)
    for path in sorted(cached_npz.rglob("*.npz")):
        a = np.load(path)
        b = np.load(viewed_npz / path.relative_to(cached_npz))
        assert set(a.files) == set(b.files)
        # The compact warp is the same computation either way: identical.
        np.testing.assert_array_equal(a["aam_tps/warp_field"], b["aam_tps/warp_field"])
        np.testing.assert_array_equal(a["aam_tps/warp_residual"], b["aam_tps/warp_residual"])
        assert np.abs(a["aam_tps/warp"] - b["aam_tps/warp"]).max() <= 2 * wc.MARGIN_PX
        inside = np.abs(a["aam_tps/warp"] - b["aam_tps/warp"]) <= BOUND_PX + 1e-4
        assert inside.mean() > 0.999            # all but margin-clamped positions
        masks = a["aam_tps/mask"] & b["aam_tps/mask"]
        grey = np.abs(a["aam_tps/texture"].astype(int) - b["aam_tps/texture"].astype(int))
        assert (grey.max(axis=-1)[masks] <= 1).mean() > 0.95
        # Views read per frame equal what the npz holds (the same rendering).
        sequence = str(path.relative_to(cached_npz).with_suffix(""))
        rows = store.table("derived")
        row = rows[(rows["step"] == "aam_tps") & (rows["sequence_id"] == sequence)].iloc[0]
        np.testing.assert_array_equal(b["aam_tps/texture"][1],
                                      open_output(store, row["array_path"], "texture")[1])

    # A materialised store carries the sources: its views read the same.
    sub_url = tmp_path / "sub"
    materialise(store, stage="registered:aam_tps", out=sub_url, progress=False)
    sub = Store.open(sub_url)
    np.testing.assert_array_equal(open_output(sub, prefix, "image3d")[2],
                                  open_output(store, prefix, "image3d")[2])


def test_global_frames_are_composed_on_read_within_the_bound(views_store):
    """register_global's default layout stores one template warp per sequence;
    each frame's global warp, composed on read, equals the composition the
    cache stored from the exact warps within the two encodings' errors: the
    template warp's moved through the Step-2 warp's slope, plus the Step-2
    warp's own (and cv2's 1/64 px twice)."""
    from d3dfacs.store import Store
    from d3dfacs.transforms import run
    from d3dfacs.transforms.views import ComposedRenderings, renderings
    store = views_store
    cached = {p.split("/")[2]: p for p in _prefixes(store, "global_aam_tps")}
    writable = Store.open(store.url, mode="r+")
    report = run(writable, "register_global", params={"method": "aam_tps"}, executor="serial",
                 progress=False)
    assert report.computed and not report.failed
    store.refresh()
    for prefix in _prefixes(store, "global_aam_tps"):
        stored = {name for name, _ in store.zarr_root[prefix].arrays()}
        assert WARP_FIELD not in stored and not stored & set(RENDERINGS)
        views = renderings(store, prefix)
        assert isinstance(views, ComposedRenderings)
        old = cached[prefix.split("/")[2]]
        step2 = views.frame_warps
        for i in range(views.n_frames):
            exact = store.open_array(f"{old}/warp")[i]
            frame = step2.warp(i)
            # The Step-2 warp's largest bilinear slope, px per px, over each 2x2 cell.
            slope = max(np.abs(np.diff(frame[..., k], axis=a)).max()
                        for k in range(2) for a in range(2))
            limit = BOUND_PX * (1 + 2 * slope) + 2 * (2 / 64) * slope + 1e-4
            inside = (np.abs(exact) < 1e6).all(-1)
            for k, n in enumerate((views.cols, views.rows)):
                inside &= (exact[..., k] > 1) & (exact[..., k] < n - 2)
            error = np.abs(views.frame(i, "warp") - exact).max(-1)
            assert error[inside].max() <= limit, (prefix, i, error[inside].max(), limit)
            # The worst case adds both errors; typically each is far below its bound.
            assert np.median(error[inside]) <= BOUND_PX
            mask_old = store.open_array(f"{old}/mask")[i]
            assert (mask_old != views.frame(i, "mask")).mean() < 0.01
            grey = np.abs(views.frame(i, "texture").astype(int)
                          - store.open_array(f"{old}/texture")[i].astype(int)).max(-1)
            assert (grey[mask_old & views.frame(i, "mask")] <= 1).mean() > 0.95
        # What the default layout stores per sequence: one template warp, not n frames.
        field = store.open_array(f"{prefix}/template_warp_field")
        assert field.shape[0] == 1 and views.n_frames > 1


@pytest.mark.parametrize("step", ["aam_tps", "global_aam_tps"])
def test_sampling_at_points_equals_the_full_frame_there(views_store, step):
    """sample_frame computes the renderings at a few pixels only: the values
    the whole rendered frame has at those pixels, but for cv2's 1/32-px
    position rounding in the whole frame (<= 1/64 px per axis: 1 grey level
    but at the sharpest edges, 0.01 mm but on the steepest slopes)."""
    from d3dfacs.transforms.views import renderings, sample_frame
    store = views_store
    rng = np.random.default_rng(3)
    for prefix in _prefixes(store, step):
        views = renderings(store, prefix)
        rows = rng.integers(0, views.rows, 500)
        cols = rng.integers(0, views.cols, 500)
        for i in (0, views.n_frames - 1):
            sampled = sample_frame(store, prefix, i, rows, cols)
            full = {name: views.frame(i, name)[rows, cols] for name in RENDERINGS[1:]}
            assert (sampled["mask"] == full["mask"]).mean() > 0.99
            both = sampled["mask"] & full["mask"]
            points = views.warp_at(i, rows, cols)[:, None]
            sources = views._sources()
            for name, level in (("texture", 1.0), ("image3d", 0.01)):
                slope, _ = _slope(sources[name][i], sources["mask"][i])
                limit = level + (2 / 64) * _at(slope, points)[0][:, 0] + 1e-4
                diff = np.abs(sampled[name].astype(np.float64) - full[name]).max(-1)
                assert np.all(diff[both] <= limit[both]), (name, (diff - limit)[both].max())


def test_nearest_covered_vertex_is_the_brute_force_nearest():
    from d3dfacs.transforms.sample_meshes import nearest_covered_vertices
    rng = np.random.default_rng(5)
    step = 4
    ys, xs = np.mgrid[0:120:step, 0:96:step]
    keep = rng.random(ys.shape) < 0.8
    grid_px = np.stack([xs[keep], ys[keep]], 1)
    covered = rng.random(len(grid_px)) < 0.3
    near = nearest_covered_vertices(grid_px, step, covered, (120, 96))
    assert np.array_equal(near[covered], np.flatnonzero(covered))
    distance = np.linalg.norm(grid_px[:, None, :] - grid_px[None, covered, :], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(grid_px - grid_px[near], axis=1),
                               distance.min(axis=1))
    assert covered[near].all()
    with pytest.raises(ParameterError):
        nearest_covered_vertices(grid_px, step, np.zeros(len(grid_px), bool), (120, 96))


def test_codec_refuses_displacements_without_an_int16_code():
    """A displacement past +-2047 px (32767 steps of 1/16 px) has no code:
    casting it would be undefined behaviour. A 2100-px-wide frame whose
    every pixel maps to its last column needs ~2099 px; the error is one
    line naming the array and the range. NaN, which passes a ``max() >
    limit`` test, is refused by the encoder's last guard too."""
    rows, cols = 3, 2100
    warp = np.stack(np.broadcast_arrays(np.float32(cols - 1),
                                        np.arange(rows, dtype=np.float32)[:, None]
                                        + np.zeros((1, cols), np.float32)), -1)
    with pytest.raises(FixedPointRangeError) as error:
        wc.encode_warp(warp, 7)
    assert "\n" not in str(error.value) and "+-2047.94 px" in str(error.value)
    with pytest.raises(FixedPointRangeError, match=r"residual\[0, 1\] = nan"):
        wc._codes(np.array([[0.0, np.nan]], np.float32), wc.DEFAULT_STEP_PX, "residual")
