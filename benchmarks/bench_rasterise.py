"""Benchmark Step 1 (UV-to-3D images): rasterisers and storage encodings.

Run ``.venv/bin/python benchmarks/bench_rasterise.py`` (paper size: a 30K
vertex, 59K face face-like mesh in a 1024x1280 UV image) or add ``--quick``
(256x320, 1.9K vertices). Everything runs on one core except the threaded
multi-frame row. Prints two tables:

1. ms per frame for the fused numba kernel (``mesh_to_image3d``), the
   two-pass numba kernel (``rasterise_faces`` + ``interpolate``), a
   vectorised-numpy per-triangle bounding-box rasteriser and
   ``skimage.draw.polygon`` per triangle + barycentric weights, with each
   one's speed-up over the numpy baseline and agreement with the fused
   kernel.
2. For every encoding of ``d3dfacs.geometry.image3d.encoding_candidates``: MB per
   frame on disk, write and read ms per frame, max error in mm, and the
   size ratio against ``np.save`` of raw float32 (what a user would
   otherwise do).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings

import numpy as np

from d3dfacs.geometry.image3d import (DEFAULT_ENCODING, check_image3d_range, encoding_candidates,
                                      fixed_point_view, mesh_to_image3d, meshes_to_image3d,
                                      sample_image3d)
from d3dfacs.geometry.raster import interpolate, rasterise_faces, rasterise_interpolate, uv_to_px

from _results import add_result_arguments, command_line, result_name, write_result


def face_mesh(n_rows=150, n_cols=200, *, jitter=0.25, noise_mm=0.0, seed=0):
    """A face-like head surface as a jittered grid in cylindrical UV.

    An ellipsoidal head (semi-axes 80, 110, 100 mm) seen over 200 degrees
    of the cylinder, with a nose, brows and eye sockets, z toward the
    camera; ``jitter`` moves interior UVs by up to that fraction of a grid
    cell (small enough that no triangle flips) and ``noise_mm`` adds
    Gaussian scanner noise to the positions. Returns ``vertices_mm (n, 3),
    uvs (n, 2), faces (F, 3)``.
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(0.02, 0.98, n_cols)
    t = np.linspace(0.02, 0.98, n_rows)
    ss, tt = np.meshgrid(s, t)
    interior = np.zeros(ss.shape, bool)
    interior[1:-1, 1:-1] = True
    ss = ss + interior * rng.uniform(-jitter, jitter, ss.shape) * (s[1] - s[0])
    tt = tt + interior * rng.uniform(-jitter, jitter, tt.shape) * (t[1] - t[0])
    uvs = np.stack([ss.ravel(), tt.ravel()], 1)
    theta = (uvs[:, 0] - 0.5) * np.deg2rad(200)
    y = (uvs[:, 1] - 0.5) * 200.0
    r = np.sqrt(1 - (y / 110) ** 2) / np.hypot(np.sin(theta) / 80, np.cos(theta) / 100)
    r += 22 * np.exp(-(theta / 0.12) ** 2 - ((y + 5) / 22) ** 2)              # nose
    r += 6 * np.exp(-((np.abs(theta) - 0.35) / 0.15) ** 2 - ((y - 25) / 8) ** 2)  # brows
    r -= 8 * np.exp(-((np.abs(theta) - 0.3) / 0.12) ** 2 - ((y - 12) / 8) ** 2)   # eyes
    vertices = np.stack([r * np.sin(theta), y, r * np.cos(theta)], 1)
    vertices += rng.normal(0, noise_mm, vertices.shape) if noise_mm else 0.0
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, uvs, faces


def numpy_bbox(points_px, faces, attributes, shape):
    """Baseline: per-triangle bounding box, barycentrics with numpy."""
    height, width = shape
    face_index = np.full(shape, -1, np.int32)
    out = np.zeros(shape + (attributes.shape[1],), np.float32)
    for f, (ia, ib, ic) in enumerate(faces):
        (ax, ay), (bx, by), (cx, cy) = points_px[ia], points_px[ib], points_px[ic]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if not abs(area) > 1e-12:
            continue
        x0, x1 = max(int(np.ceil(min(ax, bx, cx))), 0), min(int(np.floor(max(ax, bx, cx))), width - 1)
        y0, y1 = max(int(np.ceil(min(ay, by, cy))), 0), min(int(np.floor(max(ay, by, cy))), height - 1)
        if x0 > x1 or y0 > y1:
            continue
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        wa = ((bx - xs) * (cy - ys) - (by - ys) * (cx - xs)) / area
        wb = ((cx - xs) * (ay - ys) - (cy - ys) * (ax - xs)) / area
        wc = 1 - wa - wb
        inside = (wa >= -1e-9) & (wb >= -1e-9) & (wc >= -1e-9)
        yy, xx = ys[inside], xs[inside]
        face_index[yy, xx] = f
        out[yy, xx] = (wa[inside, None] * attributes[ia] + wb[inside, None] * attributes[ib]
                       + wc[inside, None] * attributes[ic])
    return face_index, out


def skimage_polygon(points_px, faces, attributes, shape):
    """Baseline: ``skimage.draw.polygon`` per triangle, then barycentrics."""
    from skimage.draw import polygon

    face_index = np.full(shape, -1, np.int32)
    out = np.zeros(shape + (attributes.shape[1],), np.float32)
    for f, tri in enumerate(faces):
        p = points_px[tri]
        rr, cc = polygon(p[:, 1], p[:, 0], shape)
        if len(rr) == 0:
            continue
        (ax, ay), (bx, by), (cx, cy) = p
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if not abs(area) > 1e-12:
            continue
        wa = ((bx - cc) * (cy - rr) - (by - rr) * (cx - cc)) / area
        wb = ((cx - cc) * (ay - rr) - (cy - rr) * (ax - cc)) / area
        wc = 1 - wa - wb
        face_index[rr, cc] = f
        out[rr, cc] = (wa[:, None] * attributes[tri[0]] + wb[:, None] * attributes[tri[1]]
                       + wc[:, None] * attributes[tri[2]])
    return face_index, out


def timed(fn, repeats):
    """Median seconds of ``repeats`` calls (after one warm-up) and the last result."""
    result = fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def bench_rasterisers(mesh, shape, repeats, baseline_repeats):
    vertices, uvs, faces = mesh
    points_px = uv_to_px(uvs, shape)
    fused_s, image = timed(lambda: mesh_to_image3d(vertices, uvs, faces, faces, shape), repeats)

    def two_pass():
        face_index, bary = rasterise_faces(points_px, faces, shape)
        return face_index, interpolate(face_index, bary, faces, vertices)

    rows = [("fused numba (mesh_to_image3d)", fused_s, (image.face_index, image.xyz_mm))]
    rows.append(("fused numba kernel only (rasterise_interpolate)",
                 *timed(lambda: rasterise_interpolate(points_px, faces, faces, vertices, shape),
                        repeats)))
    rows.append(("two-pass numba (rasterise_faces+interpolate)",
                 *timed(two_pass, repeats)))
    rows.append(("numpy per-triangle bbox (baseline)",
                 *timed(lambda: numpy_bbox(points_px, faces, vertices, shape), baseline_repeats)))
    rows.append(("skimage.draw.polygon per triangle (baseline)",
                 *timed(lambda: skimage_polygon(points_px, faces, vertices, shape),
                        baseline_repeats)))
    numpy_s = rows[3][1]
    print(f"\n## Rasterise one {shape[0]}x{shape[1]} frame ({len(vertices)} vertices, "
          f"{len(faces)} faces, coverage {image.coverage:.3f}), one core")
    print(f"{'method':48s} {'ms/frame':>9s} {'x numpy':>8s} {'mask agree':>11s} "
          f"{'max |dxyz| mm':>14s}")
    table = []
    for name, seconds, (face_index, xyz) in rows:
        both = (face_index >= 0) & image.mask
        agree = np.mean((face_index >= 0) == image.mask)
        diff = float(np.abs(xyz[both] - image.xyz_mm[both]).max()) if both.any() else np.nan
        print(f"{name:48s} {seconds * 1e3:9.1f} {numpy_s / seconds:8.1f} {agree:11.6f} "
              f"{diff:14.2e}")
        table.append({"method": name, "ms/frame": seconds * 1e3, "x numpy": numpy_s / seconds,
                      "mask agree": agree, "max |dxyz| mm": diff})

    n_frames = 4
    frames = [(vertices, uvs, faces, faces)] * n_frames
    for threads in (1, 2):
        seconds, _ = timed(lambda: meshes_to_image3d(frames, shape, n_threads=threads), 1)
        print(f"{f'meshes_to_image3d, {n_frames} frames, {threads} thread(s)':48s} "
              f"{seconds / n_frames * 1e3:9.1f} ms/frame")
        table.append({"method": f"meshes_to_image3d, {n_frames} frames, {threads} thread(s)",
                      "ms/frame": seconds / n_frames * 1e3})

    # Accuracy between vertices: bilinear samples at every vertex's UV.
    sampled, weight = sample_image3d(image.xyz_mm, image.mask, points_px)
    full = weight > 1 - 1e-9
    err = np.linalg.norm(sampled[full] - vertices[full], axis=1)
    print(f"bilinear sample at {full.sum()} vertex UVs (all 4 neighbours covered): "
          f"median {np.median(err):.5f} mm, p99 {np.percentile(err, 99):.5f} mm, "
          f"max {err.max():.5f} mm")
    accuracy = [{"vertex UVs (4 neighbours covered)": int(full.sum()),
                 "median mm": float(np.median(err)), "p99 mm": float(np.percentile(err, 99)),
                 "max mm": float(err.max())}]
    return image, table, accuracy


def disk_bytes(path):
    return sum(os.path.getsize(os.path.join(root, name))
               for root, _, names in os.walk(path) for name in names)


def bench_encodings(frames, repeats, label):
    import zarr

    n_frames, rows, cols, _ = frames.shape
    raw_mb = frames[0].nbytes / 1e6
    print(f"\n## Store {n_frames} {rows}x{cols} 3D image frames ({label}); "
          f"raw float32 {raw_mb:.2f} MB/frame; default {DEFAULT_ENCODING}")
    print(f"{'encoding':32s} {'MB/frame':>9s} {'x smaller':>9s} {'write ms':>9s} "
          f"{'read ms':>8s} {'max err mm':>11s}")
    table = []
    with tempfile.TemporaryDirectory() as tmp:
        def npy():
            for i in range(n_frames):
                np.save(os.path.join(tmp, f"npy_{i}.npy"), frames[i])
        write_s, _ = timed(npy, repeats)
        read_s, _ = timed(lambda: [np.load(os.path.join(tmp, f"npy_{i}.npy"))
                                   for i in range(n_frames)], repeats)
        print(f"{'np.save float32 (baseline)':32s} {raw_mb:9.2f} {1.0:9.2f} "
              f"{write_s / n_frames * 1e3:9.1f} {read_s / n_frames * 1e3:8.1f} {0.0:11.5f}")
        table.append({"encoding": "np.save float32 (baseline)", "MB/frame": raw_mb,
                      "x smaller": 1.0, "write ms/frame": write_s / n_frames * 1e3,
                      "read ms/frame": read_s / n_frames * 1e3, "max err mm": 0.0})
        for name, kwargs in {**encoding_candidates((rows, cols)),
                             **previous_default((rows, cols))}.items():
            path = os.path.join(tmp, name)
            array = fixed_point_view(zarr.create_array(path, shape=frames.shape, **kwargs))

            def write():
                for i in range(n_frames):
                    array[i] = frames[i]

            def read():
                return np.stack([array[i] for i in range(n_frames)])

            write_s, _ = timed(write, repeats)
            read_s, back = timed(read, repeats)
            mb = disk_bytes(path) / 1e6 / n_frames
            err = float(np.abs(back - frames).max())
            print(f"{name:32s} {mb:9.2f} {raw_mb / mb:9.2f} {write_s / n_frames * 1e3:9.1f} "
                  f"{read_s / n_frames * 1e3:8.1f} {err:11.5f}")
            table.append({"encoding": name, "MB/frame": mb, "x smaller": raw_mb / mb,
                          "write ms/frame": write_s / n_frames * 1e3,
                          "read ms/frame": read_s / n_frames * 1e3, "max err mm": err})
    return table


def previous_default(shape) -> dict:
    """The encoding of earlier stores (numcodecs filters, outside the Zarr v3
    specification), for comparison in the same run."""
    from zarr.codecs import BloscCodec, TransposeCodec
    from zarr.codecs.numcodecs import Delta, FixedScaleOffset
    rows, cols = shape
    return {"numcodecs int16-planar-delta-lz4 (previous default, not portable)": dict(
        dtype="float32", chunks=(1, rows, cols, 3), fill_value=0.0, serializer="auto",
        filters=[TransposeCodec(order=(0, 3, 1, 2)),
                 FixedScaleOffset(offset=0.0, scale=100.0, dtype="<f4", astype="<i2"),
                 Delta(dtype="<i2")],
        compressors=[BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", typesize=2)])}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (seconds)")
    parser.add_argument("--encodings-only", action="store_true",
                        help="skip the rasteriser comparison (table 1)")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr")
    if args.quick:
        shape, grid, repeats, base_repeats, n_frames = (256, 320), (38, 50), 3, 1, 2
    else:
        shape, grid, repeats, base_repeats, n_frames = (1024, 1280), (150, 200), 7, 1, 4
    meta = {"UV map": f"{shape[0]}x{shape[1]}", "mesh grid": f"{grid[0]}x{grid[1]}",
            "frames (encodings)": n_frames}
    if args.encodings_only:
        image = mesh_to_image3d(*face_mesh(*grid)[:3], None, shape)
    else:
        image, table, accuracy = bench_rasterisers(face_mesh(*grid), shape, repeats, base_repeats)
        write_result(result_name("rasterisers", args.quick),
                     {"rasterise one frame, one core": table,
                      "bilinear sampling at vertex UVs": accuracy},
                     command=command_line(__file__, argv),
                     meta={**meta, "median of": repeats, "baselines median of": base_repeats},
                     results_dir=args.results_dir)
    encodings = {}

    for noise_mm in (0.0, 0.1):
        frames = []
        for i in range(n_frames):
            mesh = face_mesh(*grid, noise_mm=noise_mm, seed=i)
            frames.append(mesh_to_image3d(mesh[0], mesh[1], mesh[2], None, shape).xyz_mm)
        frames = np.stack(frames)
        check_image3d_range(frames)
        label = f"smooth face mesh, vertex noise {noise_mm} mm"
        encodings[label] = bench_encodings(frames, 3, f"{label}, coverage {image.coverage:.2f}")
    write_result(result_name("image3d_encodings", args.quick), encodings,
                 command=command_line(__file__, argv), meta={**meta, "median of": 3},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
