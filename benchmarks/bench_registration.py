"""Registration benchmarks: trackers, AAM fitting, dense TPS warps and their error.

Run ``.venv/bin/python benchmarks/bench_registration.py`` (a few minutes)
or with ``--quick`` (under a minute). Prints tables; every ratio compares
against the baseline a user would otherwise reach for, timed in the same run.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.ndimage import map_coordinates
from scipy.spatial import Delaunay
from skimage.transform import ThinPlateSplineTransform, warp as sk_warp

from d3dfacs.registration.aam import _Pyramid, build_aam, fit_aam
from d3dfacs.registration.synthetic import bump_field, face_landmarks, planted_sequence
from d3dfacs.registration.tps import default_grid_step, dense_tps_warp, evaluate_tps, fit_tps
from d3dfacs.registration.track import (track_aam_flow, track_aam_tps, track_lk,
                                        track_lk_tps)
from d3dfacs.registration.warp import identity_warp, resample, resample_masked

from _results import add_result_arguments, command_line, result_name, write_result


def timed(fn, repeat=1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def control_points(shape, n_points, seed=0):
    rng = np.random.default_rng(seed)
    rows, cols = shape
    if n_points == 47:
        src = face_landmarks(shape)
    else:
        side = int(np.ceil(np.sqrt(n_points)))
        gx, gy = np.meshgrid(np.linspace(0.15 * cols, 0.85 * cols, side),
                             np.linspace(0.15 * rows, 0.85 * rows, side))
        src = np.column_stack([gx.ravel(), gy.ravel()])[rng.choice(side * side, n_points,
                                                                  replace=False)]
        src += rng.uniform(-0.2, 0.2, src.shape) * (0.7 * cols / side)
    dst = src + bump_field(src, shape, 6.0 * rows / 128) + rng.normal(0, 0.1, src.shape)
    return src, dst


def bench_trackers(shapes, n_frames):
    print("\n## Trackers: ms per frame on a planted sequence "
          f"({n_frames} frames; 6 px peak per 128 rows, 8% gain drift, noise 2)")
    print(f"{'size':>10} {'method':>9} {'ms/frame':>9} {'err face px':>12} "
          f"{'err hull px':>12} {'peak px':>8} {'folds':>6}")
    table = []
    for shape in shapes:
        seq = planted_sequence(shape, n_frames)
        annotated = {i: seq.landmarks[i] for i in (0, n_frames // 2, n_frames - 1)}
        face = cv2.erode(seq.mask.astype(np.uint8), np.ones((5, 5))).astype(bool)
        rows, cols = shape
        y, x = np.mgrid[0:rows, 0:cols]
        hull = Delaunay(seq.landmarks[0]).find_simplex(
            np.column_stack([x.ravel(), y.ravel()])).reshape(shape) >= 0
        peak = np.linalg.norm(seq.warps[-1] - identity_warp(shape), axis=-1).max()
        runs = {
            "lk": lambda: track_lk(seq.frames, 0, seq.landmarks[0]),
            "lk_tps": lambda: track_lk_tps(seq.frames, 0, seq.landmarks[0], mask=seq.mask),
            "aam_tps": lambda: track_aam_tps(seq.frames, 0, annotated),
            "aam_flow": lambda: track_aam_flow(seq.frames, 0, annotated, mask=seq.mask),
        }
        for name, fn in runs.items():
            seconds, result = timed(fn)
            error = np.linalg.norm(result.warps[-1] - seq.warps[-1], axis=-1)
            print(f"{shape[0]}x{shape[1]:<5} {name:>9} {1000 * seconds / n_frames:9.1f} "
                  f"{error[face].mean():12.3f} {error[hull].mean():12.3f} {peak:8.1f} "
                  f"{int(result.folds.max()):6d}")
            table.append({"size": f"{shape[0]}x{shape[1]}", "method": name,
                          "ms/frame": 1000 * seconds / n_frames,
                          "err face px": error[face].mean(), "err hull px": error[hull].mean(),
                          "peak motion px": peak, "max folds": int(result.folds.max())})
    return table


def bench_aam_fit(shape, n_frames=10):
    print(f"\n## AAM fit at {shape[0]}x{shape[1]} (47 landmarks, model from 3 frames)")
    seq = planted_sequence(shape, n_frames)
    index = [0, n_frames // 2, n_frames - 1]
    aam = build_aam(seq.frames[index], seq.landmarks[index])
    times, errors, iterations = [], [], []
    result = fit_aam(aam, seq.frames[0], seq.landmarks[0])
    for i in range(n_frames):
        start = time.perf_counter()
        result = fit_aam(aam, _Pyramid(seq.frames[i]), initial_params=result.params,
                         initial_pose=result.pose)
        times.append(time.perf_counter() - start)
        errors.append(np.linalg.norm(result.landmarks - seq.landmarks[i], axis=1).mean())
        iterations.append(result.n_iterations)
    print(f"reference pixels {aam.sampling.shape[0]}, params {aam.n_params} + 4 pose")
    print(f"fit ms/frame: median {1000 * np.median(times):.1f}, max {1000 * max(times):.1f} "
          f"(target < 100); mean landmark error {np.mean(errors):.3f} px; "
          f"residual evaluations median {int(np.median(iterations))}")
    return [{"size": f"{shape[0]}x{shape[1]}", "reference pixels": int(aam.sampling.shape[0]),
             "fit ms/frame median": 1000 * np.median(times), "fit ms/frame max": 1000 * max(times),
             "mean landmark error px": float(np.mean(errors)),
             "residual evaluations median": int(np.median(iterations))}]


def bench_tps_speed(shapes, counts, skimage_limit):
    print("\n## Dense TPS warp + resample of one RGB frame (ms), ours vs baselines")
    print(f"{'size':>10} {'points':>6} {'ours':>8} {'scipy RBF':>10} {'ratio':>7} "
          f"{'skimage':>9} {'ratio':>7} {'skimage ctrl err px':>19}")
    table = []
    for shape in shapes:
        image = (np.random.default_rng(0).random(shape + (3,)) * 255).astype(np.uint8)
        rows, cols = shape
        y, x = np.mgrid[0:rows, 0:cols]
        pixels = np.column_stack([x.ravel(), y.ravel()]).astype(np.float64)
        for n in counts:
            src, dst = control_points(shape, n)
            ours, _ = timed(lambda: resample(image, dense_tps_warp(src, dst, shape)), repeat=3)

            def rbf():
                field = RBFInterpolator(src, dst, kernel="thin_plate_spline")(pixels)
                return resample(image, field.reshape(rows, cols, 2).astype(np.float32))
            rbf_s, _ = timed(rbf)
            sk_text = f"{'skipped':>9} {'':>7} {'':>19}"
            row = {"size": f"{rows}x{cols}", "points": n, "ours ms": 1000 * ours,
                   "scipy RBFInterpolator ms": 1000 * rbf_s, "scipy ratio": rbf_s / ours,
                   "skimage TPS + warp ms": "not run", "skimage ratio": None,
                   "skimage ctrl err px": None}
            if rows * cols * n <= skimage_limit:
                # skimage's warp wants the map from output to input (x, y).
                def skimage_run():
                    tform = ThinPlateSplineTransform.from_estimate(src, dst)
                    return tform, sk_warp(image, tform, order=1, preserve_range=True)
                sk_s, (tform, _) = timed(skimage_run)
                ctrl = np.linalg.norm(tform(src) - dst, axis=1).max()
                sk_text = f"{1000 * sk_s:9.0f} {sk_s / ours:7.1f} {ctrl:19.4f}"
                row.update({"skimage TPS + warp ms": 1000 * sk_s, "skimage ratio": sk_s / ours,
                            "skimage ctrl err px": float(ctrl)})
            print(f"{rows}x{cols:<5} {n:6d} {1000 * ours:8.1f} {1000 * rbf_s:10.0f} "
                  f"{rbf_s / ours:7.1f} {sk_text}")
            table.append(row)
    return table


def bench_masked_resample(shapes):
    print("\n## Resampling a 3D image with holes (ms per frame; error mm at covered samples)")
    print(f"{'size':>10} {'plain remap':>12} {'masked':>8} {'ratio':>6} {'scipy masked':>13} "
          f"{'ratio':>6} {'plain max err':>14} {'masked max err':>15}")
    table = []
    for shape in shapes:
        rows, cols = shape
        y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
        scale = 256.0 / rows              # a 256 mm face whatever the map size
        xyz = np.stack([x * scale, y * scale, 400 + 0.5 * x * scale], -1).astype(np.float32)
        rng = np.random.default_rng(0)
        mask = np.ones(shape, bool)
        mask[:, int(0.9 * cols):] = False
        for cy, cx in rng.integers(0, [rows, int(0.9 * cols)], (40, 2)):
            mask[max(cy - 4, 0):cy + 4, max(cx - 4, 0):cx + 4] = False
        xyz[~mask] = 0
        warp = identity_warp(shape) + rng.uniform(-0.5, 0.5, (rows, cols, 2)).astype(np.float32)
        plain_s, plain = timed(lambda: resample(xyz, warp), repeat=3)
        masked_s, (masked, covered) = timed(lambda: resample_masked(xyz, mask, warp), repeat=3)

        def scipy_masked():     # the same normalised convolution with map_coordinates
            coords = [warp[..., 1], warp[..., 0]]
            weight = map_coordinates(mask.astype(np.float32), coords, order=1)
            values = np.stack([map_coordinates(xyz[..., k], coords, order=1)
                               for k in range(3)], -1)
            return values / np.maximum(weight, 1e-6)[..., None]
        scipy_s, _ = timed(scipy_masked)
        truth = np.stack([warp[..., 0] * scale, warp[..., 1] * scale,
                          400 + 0.5 * warp[..., 0] * scale], -1)
        plain_err = np.linalg.norm(plain - truth, axis=-1)[covered].max()
        masked_err = np.linalg.norm(masked - truth, axis=-1)[covered].max()
        print(f"{rows}x{cols:<5} {1000 * plain_s:12.1f} {1000 * masked_s:8.1f} "
              f"{masked_s / plain_s:6.2f} {1000 * scipy_s:13.0f} {scipy_s / masked_s:6.1f} "
              f"{plain_err:14.1f} {masked_err:15.2f}")
        table.append({"size": f"{rows}x{cols}", "plain remap ms": 1000 * plain_s,
                      "masked ms": 1000 * masked_s, "masked / plain": masked_s / plain_s,
                      "scipy masked ms": 1000 * scipy_s, "scipy / masked": scipy_s / masked_s,
                      "plain max err mm": float(plain_err), "masked max err mm": float(masked_err)})
    return table


def bench_tps_error(shapes, counts):
    print("\n## TPS grid approximation error vs the exact spline (px), default grid step")
    print(f"{'size':>10} {'points':>6} {'step':>4} {'max':>8} {'p99':>8} "
          f"{'ctrl: field vs exact':>21} {'ctrl: lookup - dst':>19}")
    table = []
    for shape in shapes:
        rows, cols = shape
        rng = np.random.default_rng(1)
        sub = rng.choice(rows * cols, min(rows * cols, 200_000), replace=False)
        pixels = np.column_stack([sub % cols, sub // cols]).astype(np.float64)
        for n in counts:
            src, dst = control_points(shape, n)
            model = fit_tps(src, dst)
            field = dense_tps_warp(src, dst, shape)
            error = np.linalg.norm(field.reshape(-1, 2)[sub] - evaluate_tps(model, pixels), axis=1)
            corners = np.floor(src).astype(int)
            near = (corners[:, None] + np.array([[0, 0], [1, 0], [0, 1], [1, 1]])).reshape(-1, 2)
            at_ctrl = np.linalg.norm(field[near[:, 1], near[:, 0]]
                                     - evaluate_tps(model, near.astype(np.float64)), axis=1).max()
            lookup = np.stack([map_coordinates(field[..., k].astype(np.float64),
                                               [src[:, 1], src[:, 0]], order=1)
                               for k in range(2)], axis=1)
            ctrl = np.linalg.norm(lookup - dst, axis=1).max()
            print(f"{rows}x{cols:<5} {n:6d} {default_grid_step(shape):4d} {error.max():8.4f} "
                  f"{np.percentile(error, 99):8.4f} {at_ctrl:21.5f} {ctrl:19.4f}")
            table.append({"size": f"{rows}x{cols}", "points": n, "step": default_grid_step(shape),
                          "max px": float(error.max()), "p99 px": float(np.percentile(error, 99)),
                          "field at ctrl-adjacent px vs exact": float(at_ctrl),
                          "bilinear lookup at ctrl - target": float(ctrl)})
    return table


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="reduced set (about 1 minute)")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    cv2.setNumThreads(2)
    if args.quick:
        shapes, frames, counts, sk_limit = [(512, 640)], 10, [47, 500], 512 * 640 * 47
    else:
        shapes, frames, counts, sk_limit = [(512, 640), (1024, 1280)], 10, [47, 500], 512 * 640 * 500
    print(f"# bench_registration ({'quick' if args.quick else 'full'})")
    command = command_line(__file__, argv)

    def write(name, rows, **meta):
        write_result(result_name(name, args.quick), rows, command=command, meta=meta,
                     results_dir=args.results_dir)

    write("aam_fit", bench_aam_fit((512, 640)), frames=10, annotated=3)
    write("tps_error", bench_tps_error([(128, 160), (256, 320)] + shapes, counts),
          targets="smooth bump field 6 px per 128 rows + 0.1 px noise", pixels="200k random")
    write("tps_speed", bench_tps_speed(shapes, counts, sk_limit),
          ours="best of 3", baselines="one run", skimage_limit_pixels_x_points=sk_limit)
    write("masked_resample", bench_masked_resample(shapes), ours="best of 3")
    write("trackers", bench_trackers(shapes, frames), frames=frames,
          sequence="planted, 6 px peak per 128 rows, 8% gain drift, noise 2")


if __name__ == "__main__":
    main()
