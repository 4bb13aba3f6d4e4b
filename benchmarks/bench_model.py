"""Benchmark building the morphable model (Step 6) from frames on disk.

Run ``.venv/bin/python benchmarks/bench_model.py`` (1K, 5K and 20K frames
of 10K vertices = 30K coordinates, the data set ~2.4 GB of float32 on disk)
or add ``--quick`` (500 and 2K frames of 3K vertices). The rows are random
low-rank + noise data (rank 40, geometric spectrum, 0.05 mm noise) written
block by block to a Zarr v3 array, and read back block by block.

Prints:

1. For each frame count and method: build time, peak traced memory
   (see below), the eigenvalue error and largest principal
   angle against the in-memory baseline, and the time ratio against it.
   Baselines, run where the data fits: ``numpy.linalg.svd`` of the whole
   float64 matrix (only up to ``--svd-max`` frames: it is O(n² d)) and
   ``sklearn.decomposition.PCA(svd_solver="randomized")`` on the float32
   matrix loaded into memory (the memory includes the loaded matrix).
   Each measurement runs in a fresh spawned process and its memory is the
   growth of peak RSS (``ru_maxrss``) over the process's start.
2. Project (eq. 4) and reconstruct (eq. 3) latency per frame, one frame at
   a time and in batches, for the model built.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import zarr
from scipy.linalg import subspace_angles

from d3dfacs.model.linear import LinearModel
from d3dfacs.geometry.pca import streaming_pca

from _results import add_result_arguments, command_line, result_name, write_result


RANK = 40


def write_low_rank(path, n_frames, d, *, rank=40, noise_mm=0.05, block=256, seed=0):
    """(n_frames, d) float32 Zarr array: mean + scores @ basis + noise, in blocks."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(d, rank)))[0].T.astype(np.float32)
    spectrum = np.geomspace(30.0, 0.5, rank).astype(np.float32)
    mean = rng.uniform(-100, 100, size=d).astype(np.float32)
    array = zarr.open_array(path, mode="w", shape=(n_frames, d), chunks=(block, d),
                            dtype="float32", dimension_names=["frame", "coordinate"])
    for start in range(0, n_frames, block):
        b = min(block, n_frames - start)
        scores = rng.standard_normal((b, rank), dtype=np.float32) * spectrum
        noise = rng.standard_normal((b, d), dtype=np.float32) * noise_mm
        array[start:start + b] = mean + scores @ basis + noise
    return array


def _run(kind, path, k, block):
    """One measurement in a fresh process: seconds, peak RSS growth, eigenpairs."""
    import resource

    array = zarr.open_array(path, mode="r")
    rss0 = _rss_mib()
    t0 = time.perf_counter()
    if kind == "numpy.linalg.svd f64":
        eig, comps = numpy_svd(array, k)
    elif kind == "sklearn PCA in memory":
        eig, comps = sklearn_pca(array, k)
    else:
        result = streaming_pca(array, n_components=k, method=kind.split()[-1], block_size=block)
        eig, comps = result.eigenvalues, result.components
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return seconds, peak - rss0, np.asarray(eig), np.asarray(comps, dtype=np.float32)


def _rss_mib():
    import psutil
    from sklearn.decomposition import PCA  # noqa: F401  (import before the baseline)

    return psutil.Process().memory_info().rss / 2 ** 20


def measure(kind, path, k, block):
    """Run ``kind`` in a spawned child so that its peak RSS is its own."""
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_run, kind, path, k, block).result()


def numpy_svd(array, k):
    x = np.asarray(array[:], dtype=np.float64)
    x -= x.mean(axis=0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    return s[:k] ** 2 / (len(x) - 1), vt[:k]


def sklearn_pca(array, k):
    from sklearn.decomposition import PCA

    model = PCA(n_components=k, svd_solver="randomized", random_state=0).fit(array[:])
    return model.explained_variance_, model.components_


def compare(eig, comps, ref, signal):
    """Largest relative eigenvalue error and principal angle over the signal components."""
    if ref is None:
        return float("nan"), float("nan")
    ref_eig, ref_comps = ref
    rel = float(np.max(np.abs(eig[:signal] / ref_eig[:signal] - 1)))
    angle = float(np.degrees(subspace_angles(np.asarray(comps[:signal], np.float64).T,
                                             np.asarray(ref_comps[:signal], np.float64).T).max()))
    return rel, angle


def latency(model: LinearModel, frames: np.ndarray, repeats: int = 20):
    rows = []
    for batch in (1, 64, len(frames)):
        x = frames[:batch].astype(np.float64)
        t0 = time.perf_counter()
        for _ in range(repeats):
            b = model.project_rows(x)
        project_ms = (time.perf_counter() - t0) / repeats / batch * 1e3
        t0 = time.perf_counter()
        for _ in range(repeats):
            model.reconstruct(b)
        reconstruct_ms = (time.perf_counter() - t0) / repeats / batch * 1e3
        rows.append((batch, project_ms, reconstruct_ms))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="500 and 2K frames of 3K vertices")
    parser.add_argument("--frames", type=int, nargs="+", default=None)
    parser.add_argument("--vertices", type=int, default=None)
    parser.add_argument("--components", type=int, default=50)
    parser.add_argument("--block", type=int, default=256)
    parser.add_argument("--svd-max", type=int, default=None,
                        help="largest frame count for the numpy.linalg.svd baseline")
    parser.add_argument("--incremental-max", type=int, default=None,
                        help="largest frame count for the sklearn IncrementalPCA method")
    parser.add_argument("--workdir", default=None)
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    frames = args.frames or ([500, 2000] if args.quick else [1000, 5000, 20000])
    n_vertices = args.vertices or (3000 if args.quick else 10000)
    svd_max = args.svd_max or (2000 if args.quick else 1000)
    incremental_max = args.incremental_max or (2000 if args.quick else 5000)
    d, k = 3 * n_vertices, args.components

    print(f"# streaming PCA, d = {d} coordinates ({n_vertices} vertices), k = {k}, "
          f"block = {args.block} frames, float32 on disk (Zarr v3), {os.cpu_count()} cores")
    print(f"# errors over the {RANK} planted signal components, against numpy.linalg.svd "
          "where it ran, else sklearn PCA; peak MiB = peak RSS growth of a fresh process")
    header = (f"{'frames':>7} {'method':<22} {'seconds':>8} {'peak MiB':>9} "
              f"{'eig rel err':>11} {'max angle°':>10} {'time / sklearn':>15}")
    print(header)
    print("-" * len(header))
    last_model, last_frames = None, None
    build_rows = []
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        for n in frames:
            path = os.path.join(tmp, f"x{n}.zarr")
            array = write_low_rank(path, n, d, rank=RANK, block=args.block)
            kinds = [("numpy.linalg.svd f64", n <= svd_max),
                     ("sklearn PCA in memory", n * d * 4 < 8 * 2 ** 30),
                     ("streaming randomized", True),
                     ("streaming incremental", n <= incremental_max),
                     ("streaming gram", n <= 2048)]
            outcomes = {kind: measure(kind, path, k, args.block) for kind, run in kinds if run}
            ref_kind = next(iter(outcomes))
            ref = outcomes[ref_kind][2:]
            base = outcomes.get("sklearn PCA in memory", (float("nan"),))[0]
            for kind, (seconds, peak, eig, comps) in outcomes.items():
                rel, angle = compare(eig, comps, None if kind == ref_kind else ref, RANK)
                print(f"{n:>7} {kind:<22} {seconds:>8.2f} {peak:>9.0f} {rel:>11.1e} "
                      f"{angle:>10.3f} {seconds / base:>14.2f}x")
                build_rows.append({"frames": n, "method": kind, "seconds": seconds,
                                   "peak MiB": peak, "eig rel err": rel, "max angle deg": angle,
                                   "time / sklearn": seconds / base})
            print(f"{'':>7} (data {n * d * 4 / 2 ** 20:.0f} MiB as float32)")
            eig, comps = outcomes["streaming randomized"][2:]
            mean = np.asarray(array[:args.block], dtype=np.float64).mean(axis=0)
            last_model = LinearModel(mean, comps, eig)
            last_frames = np.asarray(array[:256])
    print()
    print(f"# project / reconstruct latency, k = {last_model.n_components}, d = {d}")
    print(f"{'batch':>6} {'project ms/frame':>17} {'reconstruct ms/frame':>21}")
    latency_rows = []
    for batch, p_ms, r_ms in latency(last_model, last_frames):
        print(f"{batch:>6} {p_ms:>17.3f} {r_ms:>21.3f}")
        latency_rows.append({"batch": batch, "project ms/frame": p_ms,
                             "reconstruct ms/frame": r_ms})
    write_result(result_name("model_build", args.quick),
                 {"build (peak MiB = peak RSS growth of a fresh process)": build_rows,
                  "project / reconstruct latency": latency_rows},
                 command=command_line(__file__, argv),
                 meta={"coordinates": d, "components": k, "block frames": args.block,
                       "planted rank": RANK},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
