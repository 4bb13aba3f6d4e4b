"""Materialise speed and memory against what a user would otherwise write.

Builds a store of AU12 sequences holding raw textures (texture-like images:
smooth shading plus sensor noise, stored with the store's codec), then, each
in a fresh process so that peak memory is its own:

- ``materialise store``: :func:`d3dfacs.materialise.materialise` to a new
  store (chunk files copied, then each chunk decoded once as a check);
- ``zarr.from_array``: zarr's own array copy, array by array, same codecs
  (decode + re-encode; no catalogue, no check);
- ``copytree``: ``shutil.copytree`` of the sequences' array folders (no
  catalogue, no check): the floor for moving the bytes;
- ``materialise npz``: one ``.npz`` per sequence, written block by block;
- ``np.savez``: the same arrays read whole and saved with ``numpy.savez``.

Prints seconds, decoded MB/s, peak RSS growth (Linux ``VmHWM`` after a
reset) and the time ratio against the baseline of the same output kind.

    .venv/bin/python benchmarks/bench_materialise.py            # ~0.5 GB of textures
    .venv/bin/python benchmarks/bench_materialise.py --quick    # ~40 MB
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

warnings.filterwarnings("ignore", category=UserWarning)

from _results import add_result_arguments, command_line, result_name, write_result


def make_texture_store(url, n_sequences: int, n_frames: int, rows: int, cols: int,
                       seed: int = 0):
    """A store of AU12 sequences with texture-like raw textures (no meshes)."""
    from d3dfacs.store.schema import au_code_rows, sequence_record
    from d3dfacs.facs import parse_facs
    from d3dfacs.store import Store

    store = Store.create(url)
    combo = parse_facs("12")
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    shading = 90 + 80 * np.exp(-(((x - cols / 2) / (cols / 3)) ** 2 + ((y - rows / 2) / (rows / 2.5)) ** 2))
    base = np.stack([shading * 1.1, shading * 0.85, shading * 0.75], axis=-1)
    sequences, frames, codes = [], [], []
    for k in range(n_sequences):
        subject, folder = f"S{k:02d}", "12"
        sequence_id = f"{subject}/{folder}"
        prefix = store.new_array_prefix(sequence_id, "raw", f"{k:016x}")
        group = store.begin_prefix(prefix, {"sequence_id": sequence_id, "step": "raw"})
        texture = store.create_array(group, "texture", (n_frames, rows, cols, 3), np.uint8,
                                     ("frame", "v", "u", "rgb"), chunks=(1, rows, cols, 3))
        for i in range(n_frames):
            noise = rng.normal(0, 3, (rows, cols, 3)).astype(np.float32)
            texture[i] = np.clip(base + noise + i % 7, 0, 255).astype(np.uint8)
        store.put_arrays(prefix, {"frames": (np.arange(n_frames, dtype=np.int32), ("frame",), {})})
        store.finish_prefix(group)
        sequences.append(sequence_record(subject, folder, combo, frame_numbers=range(n_frames),
                                         array_prefix=prefix, content_hash=f"{k:064x}"))
        codes += au_code_rows(sequence_id, combo)
        frames += [{"sequence_id": sequence_id, "frame": i, "frame_index": i,
                    "obj_path": f"{sequence_id}/{i}.obj", "n_vertices": 0, "n_uvs": 0,
                    "n_faces": 0, "obj_sha256": "0" * 64, "is_peak": i == n_frames - 1}
                   for i in range(n_frames)]
    subjects = [{"subject_id": k, "subject": f"S{k:02d}", "n_sequences": 1,
                 "n_frames": n_frames} for k in range(n_sequences)]
    store.commit({"sequences": pd.DataFrame(sequences), "frames": pd.DataFrame(frames),
                  "au_codes": pd.DataFrame(codes), "subjects": pd.DataFrame(subjects)})
    return store


def _kib(key: str) -> int:
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith(key))
    except (OSError, StopIteration):
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _arrays(store, prefix):
    import zarr
    group = zarr.open_group(store.zarr_root.store, path=prefix, mode="r")
    return [(name, node) for name, node in group.members(max_depth=None)
            if isinstance(node, zarr.Array)]


def run_one(method: str, src: str, out: str) -> dict:
    """Run one method in this process; returns seconds and peak RSS growth."""
    import zarr
    from d3dfacs.materialise.subset import materialise
    from d3dfacs.store import Store
    from d3dfacs.transforms.provenance import status

    store = Store.open(src)
    status(store)  # import every module first: code, not data
    prefixes = list(store.table("sequences")["array_prefix"])
    _reset_peak()
    before = _kib("VmHWM")
    started = time.perf_counter()
    if method == "materialise-store":
        materialise(store, where="12", stage="raw", out=out, format="store", progress=False)
    elif method == "materialise-npz":
        materialise(store, where="12", stage="raw", out=out, format="npz", progress=False)
    elif method == "zarr-from-array":
        dst = zarr.storage.LocalStore(os.path.join(out, "zarr"))
        for prefix in prefixes:
            for name, array in _arrays(store, prefix):
                zarr.from_array(dst, data=array, name=f"{prefix}/{name}",
                                attributes=array.attrs.asdict())
    elif method == "copytree":
        for prefix in prefixes:
            shutil.copytree(os.path.join(src, "zarr", prefix), os.path.join(out, "zarr", prefix))
    elif method == "np-savez":
        os.makedirs(out)
        for k, prefix in enumerate(prefixes):
            np.savez(os.path.join(out, f"{k}.npz"),
                     **{f"raw/{name}": array[...] for name, array in _arrays(store, prefix)})
    else:
        raise SystemExit(f"unknown method {method}")
    seconds = time.perf_counter() - started
    return {"seconds": seconds, "peak_growth_mb": (_kib("VmHWM") - before) / 1024}


METHODS = [("materialise-store", "zarr-from-array"), ("zarr-from-array", None),
           ("copytree", "zarr-from-array"), ("materialise-npz", "np-savez"), ("np-savez", None)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a ~40 MB store")
    parser.add_argument("--sequences", type=int, default=None)
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--size", default=None, help="ROWSxCOLS of a texture")
    parser.add_argument("--one", nargs=3, metavar=("METHOD", "SRC", "OUT"), help=argparse.SUPPRESS)
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(*args.one)))
        return
    n_sequences = args.sequences or (2 if args.quick else 4)
    n_frames = args.frames or (20 if args.quick else 40)
    rows, cols = map(int, (args.size or ("512x640" if args.quick else "1024x1280")).split("x"))
    texture_mb = n_sequences * n_frames * rows * cols * 3 / 1e6
    with tempfile.TemporaryDirectory(prefix="bench_materialise_") as tmp:
        src = os.path.join(tmp, "src")
        started = time.perf_counter()
        make_texture_store(src, n_sequences, n_frames, rows, cols)
        on_disk = sum(p.stat().st_size for p in Path(src).rglob("*") if p.is_file()) / 1e6
        print(f"store: {n_sequences} sequences x {n_frames} frames of {rows}x{cols} RGB = "
              f"{texture_mb:.0f} MB of textures ({on_disk:.0f} MB on disk), built in "
              f"{time.perf_counter() - started:.0f} s")
        results = {}
        for method, _ in METHODS:
            out = os.path.join(tmp, method)
            done = subprocess.run([sys.executable, __file__, "--one", method, src, out],
                                  capture_output=True, text=True)
            if done.returncode:
                print(done.stderr[-2000:], file=sys.stderr)
                raise SystemExit(f"{method} failed")
            results[method] = json.loads(done.stdout.strip().splitlines()[-1])
            shutil.rmtree(out, ignore_errors=True)
        rows_out = []
        for method, baseline in METHODS:
            r = results[method]
            ratio = (f"{results[baseline]['seconds'] / r['seconds']:.2f}x faster than {baseline}"
                     if baseline else "(baseline)")
            rows_out.append({"method": method, "seconds": round(r["seconds"], 2),
                             "MB/s (decoded)": round(texture_mb / r["seconds"], 0),
                             "peak RSS growth MB": round(r["peak_growth_mb"], 1),
                             "vs baseline": ratio})
        print(pd.DataFrame(rows_out).to_string(index=False))
    write_result(result_name("materialise", args.quick), rows_out,
                 command=command_line(__file__, argv),
                 meta={"sequences": n_sequences, "frames": n_frames, "texture": f"{rows}x{cols} RGB",
                       "texture MB": round(texture_mb), "on disk MB": round(on_disk)},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
