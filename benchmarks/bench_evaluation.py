"""Dense correspondence error: speed and agreement against the scipy baseline.

For one frame: the canonical image (``mesh_to_image3d`` of the canonical
points) and the dense error map of a smooth warp, ours
(``dense_error_map``: ``cv2.remap`` of the masked image and of the mask,
renormalised) against what a user would otherwise write with the project's
exact sampler (``d3dfacs.geometry.image3d.sample_image3d``: ``scipy.ndimage.
map_coordinates`` at the neutral face's pixels) and ``numpy`` norms. The
agreement column is the largest difference between the two error maps (mm):
older OpenCV rounded float remap positions to 1/32 px; the OpenCV 5.1 here
interpolates exactly, so only float32 rounding remains.

    .venv/bin/python benchmarks/bench_evaluation.py [--quick]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from d3dfacs.evaluation.dense import FULL_WEIGHT, canonical_image, dense_error_map
from d3dfacs.geometry.image3d import sample_image3d
from d3dfacs.registration.warp import identity_warp

from _results import add_result_arguments, command_line, result_name, write_result


def cylinder_mesh(n_vertices: int, shift=(0.0, 0.0), shape=(1024, 1280)):
    rows, cols = shape
    n_t = int(np.sqrt(n_vertices * 0.8))
    n_s = max(2, n_vertices // n_t)
    s, t = np.meshgrid(np.linspace(0.05, 0.95, n_s), np.linspace(0.05, 0.95, n_t))
    theta = (s - 0.5) * np.pi * 0.8
    canonical = np.stack([80 * np.sin(theta), (t - 0.5) * 220, 80 * np.cos(theta)], -1)
    uv = np.stack([s + shift[0] / cols, t - shift[1] / rows], -1)
    index = np.arange(n_t * n_s).reshape(n_t, n_s)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([b, d, c], -1).reshape(-1, 3)]).astype(np.int32)
    return canonical.reshape(-1, 3), uv.reshape(-1, 2), faces, faces


def smooth_warp(shape, amplitude_px: float, seed: int = 0) -> np.ndarray:
    rows, cols = shape
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float64)
    field = np.zeros((rows, cols, 2))
    for k in range(2):
        for _ in range(3):
            fx, fy, phase = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0), rng.uniform(0, 6.3)
            field[..., k] += np.sin(2 * np.pi * (fx * x / cols + fy * y / rows) + phase)
    return (identity_warp(shape) + amplitude_px * field / 3).astype(np.float32)


def baseline_error_map(reference_mm, reference_mask, frame_mm, frame_mask, warp):
    """The straightforward version: exact bilinear samples at the face pixels."""
    error = np.full(reference_mask.shape, np.nan, np.float32)
    rows, cols = np.nonzero(reference_mask)
    sampled, weight = sample_image3d(frame_mm, frame_mask, warp[rows, cols].astype(np.float64))
    full = weight >= FULL_WEIGHT
    distance = np.linalg.norm(sampled - reference_mm[rows, cols], axis=1)
    error[rows[full], cols[full]] = distance[full]
    return error


def best_of(func, repeats: int):
    times, value = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        value = func()
        times.append(time.perf_counter() - started)
    return min(times), value


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one repeat")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    sizes = [(256, 320), (512, 640)] if args.quick else [(256, 320), (512, 640), (1024, 1280)]
    repeats = 1 if args.quick else 3
    n_vertices = 30000
    # Warm the numba kernels up outside the timings.
    canonical_image(*cylinder_mesh(2000, shape=(64, 80)), (64, 80))
    print(f"dense error of one frame, {n_vertices}-vertex canonical mesh, smooth warp "
          f"(+-4 px at 1024 rows, scaled), best of {repeats}")
    print(f"{'size':>10} {'canonical ms':>13} {'ours ms':>9} {'scipy ms':>9} "
          f"{'ratio':>6} {'mean mm':>8} {'max |ours-scipy| mm':>20}")
    rows = []
    for shape in sizes:
        mesh = cylinder_mesh(n_vertices, shape=shape)
        t_canonical, (reference_mm, reference_mask) = best_of(
            lambda: canonical_image(*mesh, shape), repeats)
        moved_mm, moved_mask = canonical_image(*cylinder_mesh(n_vertices, (2.0, -1.0), shape),
                                               shape)
        warp = smooth_warp(shape, 4.0 * shape[0] / 1024)
        t_ours, ours = best_of(lambda: dense_error_map(reference_mm, reference_mask, moved_mm,
                                                       moved_mask, warp), repeats)
        t_base, base = best_of(lambda: baseline_error_map(reference_mm, reference_mask,
                                                          moved_mm, moved_mask, warp), repeats)
        both = np.isfinite(ours) & np.isfinite(base)
        print(f"{shape[0]:>4}x{shape[1]:<5} {1e3 * t_canonical:>13.1f} {1e3 * t_ours:>9.1f} "
              f"{1e3 * t_base:>9.1f} {t_base / t_ours:>5.1f}x {np.nanmean(ours):>8.3f} "
              f"{np.max(np.abs(ours[both] - base[both])):>20.2e}")
        rows.append({"size": f"{shape[0]}x{shape[1]}", "canonical image ms": 1e3 * t_canonical,
                     "dense error ours ms": 1e3 * t_ours, "scipy ms": 1e3 * t_base,
                     "ratio": t_base / t_ours,
                     "max |ours - scipy| mm": float(np.max(np.abs(ours[both] - base[both])))})
    write_result(result_name("evaluation_dense_error", args.quick), rows,
                 command=command_line(__file__, argv),
                 meta={"vertices": n_vertices, "best of": repeats,
                       "baseline": "sample_image3d (scipy map_coordinates) + numpy norms"},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
