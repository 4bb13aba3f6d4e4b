"""Benchmark the store's chunk checksums: detection rate and cost.

Run ``nice -n 10 .venv/bin/python benchmarks/bench_checksums.py`` (add
``--quick`` for smaller arrays, fewer repeats, 20 flips and 5 swaps). Two parts:

1. **Detection.** A tiny synthetic corpus is ingested and taken through the
   cheapest chain to a model (rasterise, lk, register_global, sample_meshes,
   procrustes, build_model), so that every array kind the store writes is
   there: texture, vertices, faces, uvs, offsets, annotations, image3d, mask,
   coverage, registrations, Procrustes' ``mean_mm``/``vertex_weight`` and the
   model's arrays. Then ``--flips`` times (default 300, seed 16) one random
   bit of one stored chunk is flipped, the kinds taken in turn (every kind
   gets its share), ``check_store(deep=True)`` is run, and the flip undone.
   A whole-store deep check takes a few seconds, so the default 300 flips
   take ~25 min on the shared 2 cores (``--quick``: 20 flips). Also two
   chunks of one array are swapped ``--swaps`` times. Printed: detected /
   trials, per array kind. Truth is planted (we flipped the bit), so a
   miss is a miss.
2. **Cost.** Paper-size arrays (8 frames of a 1024x1280 photo-like RGB
   texture; 8 frames x 30K vertices x 3 float32) written to and read back
   from a local Zarr v3 store with the store's codec chain without and with
   the trailing ``crc32c`` codec, same run, median of ``--repeats``. Printed:
   seconds and the overhead in %.

Writes ``docs/results/checksum_detection[-quick]`` and
``checksum_cost[-quick]`` (``benchmarks/_results.py``).
"""
from __future__ import annotations

import argparse
import json
import random
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr


#: The cheapest chain to a model (LK's registration only), as in
#: ``tests/test_checksums_aggregates.py``.

from _results import add_result_arguments, command_line, result_name, write_result


MODEL_CHAIN = [("rasterise", {}), ("lk", {}), ("register_global", {"method": "lk"}),
               ("sample_meshes", {"method": "lk"}), ("procrustes", {"method": "lk"}),
               ("build_model", {"method": "lk"})]


def _chunks(store_path: Path, store) -> list[Path]:
    prefixes = list(store.table("sequences")["array_prefix"]) + \
        [p for p in store.table("derived")["array_path"] if p]
    out = []
    for prefix in prefixes:
        base = store_path / "zarr" / prefix
        meta = json.loads((base / "zarr.json").read_text())["attributes"]
        out += [base / key for key in sorted(meta["crc32c"])]
    return out


def _kind(chunk: Path) -> str:
    return str(chunk).split("/c/")[0].rsplit("/", 1)[-1]


def detection(flips: int, swaps: int, seed: int) -> dict:
    from d3dfacs.store.check import check_store
    from d3dfacs.store import Store
    from d3dfacs.testing import build_corpus, build_store

    with tempfile.TemporaryDirectory() as folder:
        raw, url = Path(folder) / "raw", Path(folder) / "store"
        build_corpus(raw, n_frames=4, subjects=2, sequences=["12", "26+25"])
        build_store(raw, url, steps=MODEL_CHAIN)
        store = Store.open(url)
        chunks = _chunks(url, store)
        assert check_store(url, deep=True).ok
        rng = random.Random(seed)
        by_kind: dict[str, list[Path]] = {}
        for chunk in chunks:
            by_kind.setdefault(_kind(chunk), []).append(chunk)
        kinds = sorted(by_kind)
        print(f"{len(chunks)} checksummed chunks of {len(kinds)} array kinds")
        found: dict[str, list[int]] = {}
        started = time.perf_counter()
        for trial in range(flips):
            chunk = rng.choice(by_kind[kinds[trial % len(kinds)]])
            original = chunk.read_bytes()
            data = bytearray(original)
            bit = rng.randrange(len(data) * 8)
            data[bit // 8] ^= 1 << (bit % 8)
            chunk.write_bytes(bytes(data))
            hit = not check_store(url, deep=True).ok
            chunk.write_bytes(original)
            found.setdefault(_kind(chunk), []).append(hit)
        seconds = time.perf_counter() - started
        total = sum(sum(v) for v in found.values())
        print(f"single-bit flips: {total}/{flips} detected by check --deep "
              f"({100 * total / flips:.1f}%), {seconds / flips:.2f} s per check")
        for kind, hits in sorted(found.items()):
            print(f"  {kind:24s} {sum(hits)}/{len(hits)}")
        by_array: dict[str, list[Path]] = {}
        for chunk in chunks:
            by_array.setdefault(str(chunk).split("/c/")[0], []).append(chunk)
        multi = [v for v in by_array.values() if len(v) > 1]
        swapped = 0
        for _ in range(swaps):
            a, b = rng.sample(rng.choice(multi), 2)
            data_a, data_b = a.read_bytes(), b.read_bytes()
            a.write_bytes(data_b)
            b.write_bytes(data_a)
            swapped += data_a == data_b or not check_store(url, deep=True).ok
            a.write_bytes(data_a)
            b.write_bytes(data_b)
        print(f"swapped chunk pairs: {swapped}/{swaps} detected")
        summary = [{"trial": "single-bit flips", "detected": total, "trials": flips,
                    "s per deep check": seconds / flips},
                   {"trial": "swapped chunk pairs", "detected": swapped, "trials": swaps}]
        per_kind = [{"array kind": kind, "detected": sum(hits), "trials": len(hits)}
                    for kind, hits in sorted(found.items())]
        return {f"detection ({len(chunks)} checksummed chunks of {len(kinds)} array kinds)":
                summary, "flips per array kind": per_kind}


def _photo_like(frames: int, rows: int, cols: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (frames, rows // 16, cols // 16, 3)).astype(np.float32)
    image = np.repeat(np.repeat(small, 16, axis=1), 16, axis=2)
    image += rng.normal(0, 6, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def _time_roundtrip(data: np.ndarray, dims, compressors, folder: Path) -> tuple[float, float]:
    from d3dfacs.store import default_chunks
    path = folder / f"a{time.perf_counter_ns()}"
    started = time.perf_counter()
    array = zarr.create_array(zarr.storage.LocalStore(path), shape=data.shape, dtype=data.dtype,
                              chunks=default_chunks(data.shape, data.dtype), compressors=compressors,
                              dimension_names=dims, fill_value=0)
    array[...] = data
    write_s = time.perf_counter() - started
    started = time.perf_counter()
    back = zarr.open_array(zarr.storage.LocalStore(path, read_only=True))[...]
    read_s = time.perf_counter() - started
    assert np.array_equal(back, data)
    shutil.rmtree(path)
    return write_s, read_s


def cost(quick: bool, repeats: int) -> list[dict]:
    import google_crc32c
    from d3dfacs.store import default_compressor
    frames = 4 if quick else 8
    size = (256, 320) if quick else (1024, 1280)
    vertices = 4000 if quick else 30000
    rng = np.random.default_rng(1)
    cases = {
        "texture (frame, v, u, rgb) uint8": (_photo_like(frames, *size), ("frame", "v", "u", "rgb")),
        "vertices_mm (frame, vertex, xyz) float32": (
            np.round(rng.normal(0, 60, (8 * frames, vertices, 3)), 4).astype(np.float32),
            ("frame", "vertex", "xyz")),
    }
    print(f"\nchecksum cost (best of {repeats} after a warm-up, runs interleaved; local disk)")
    print(f"{'array':44s} {'MB':>7s} {'write s':>9s} {'+crc s':>9s} {'write %':>8s} "
          f"{'read s':>8s} {'+crc s':>8s} {'read %':>7s}")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for label, (data, dims) in cases.items():
            with_crc = default_compressor(data.dtype, dims)
            without = with_crc[:-1]
            times = {"plain": [], "crc": []}
            for repeat in range(repeats + 1):
                order = (("plain", without), ("crc", with_crc))
                for name, chain in order if repeat % 2 else order[::-1]:
                    measured = _time_roundtrip(data, dims, chain, Path(folder))
                    if repeat:  # the first round warms caches and the allocator
                        times[name].append(measured)
            # Best of N: on a shared machine the minimum is the least disturbed run.
            w0, r0 = (min(t[i] for t in times["plain"]) for i in (0, 1))
            w1, r1 = (min(t[i] for t in times["crc"]) for i in (0, 1))
            print(f"{label:44s} {data.nbytes / 1e6:7.1f} {w0:9.3f} {w1:9.3f} "
                  f"{100 * (w1 / w0 - 1):+7.1f}% {r0:8.3f} {r1:8.3f} {100 * (r1 / r0 - 1):+6.1f}%")
            rows.append({"array": label, "MB": data.nbytes / 1e6, "write s": w0,
                         "write + crc s": w1, "write %": 100 * (w1 / w0 - 1), "read s": r0,
                         "read + crc s": r1, "read %": 100 * (r1 / r0 - 1)})
    buffer = np.random.default_rng(2).integers(0, 256, 64 << 20, dtype=np.uint8).tobytes()
    started = time.perf_counter()
    for _ in range(5):
        google_crc32c.value(buffer)
    rate = 5 * len(buffer) / (time.perf_counter() - started) / 1e9
    print(f"CRC-32C alone ({google_crc32c.implementation} implementation): {rate:.2f} GB/s "
          "over the compressed bytes, i.e. the floor of the added cost")
    rows.append({"array": f"CRC-32C alone ({google_crc32c.implementation}), GB/s",
                 "MB": len(buffer) / 1e6, "write s": rate})
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="smaller arrays, fewer repeats, 20 flips and 5 swaps (~2 min)")
    parser.add_argument("--flips", type=int, default=None, help="default 300 (20 with --quick)")
    parser.add_argument("--detection-only", action="store_true",
                        help="skip the cost part")
    parser.add_argument("--swaps", type=int, default=None, help="default 20 (5 with --quick)")
    parser.add_argument("--seed", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=15)
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    flips = args.flips or (20 if args.quick else 300)
    swaps = args.swaps or (5 if args.quick else 20)
    command = command_line(__file__, argv)
    write_result(result_name("checksum_detection", args.quick),
                 detection(flips, swaps, args.seed), command=command,
                 meta={"seed": args.seed, "corpus": "2 subjects x (12, 26+25) x 4 frames"},
                 results_dir=args.results_dir)
    if not args.detection_only:
        repeats = 3 if args.quick else args.repeats
        write_result(result_name("checksum_cost", args.quick), cost(args.quick, repeats),
                     command=command, meta={"best of": repeats},
                     results_dir=args.results_dir)


if __name__ == "__main__":
    main()
