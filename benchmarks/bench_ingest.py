"""Benchmark ingest: array codecs/chunking, and end-to-end throughput.

Run ``.venv/bin/python benchmarks/bench_ingest.py`` (paper-size frames: a
~30K-vertex, ~60K-face textured OBJ and a 1024x1280 BMP per frame) or add
``--quick`` (256x320 textures, ~2K vertices). Prints two tables:

1. **Codecs and chunks**: for texture frames and for ragged mesh rows
   (vertices, uvs, faces), each candidate Zarr v3 compressor's stored size
   (ratio to raw bytes), write MB/s and the time to read one frame back, for
   one-frame and four-frame texture chunks. This is how the store's
   defaults (``d3dfacs.store.TEXTURE_CODEC``/``MESH_CODEC``,
   ``default_chunks``) were chosen (``docs/performance.md``, "Store codecs").
2. **Ingest throughput**: ``d3dfacs.ingest.ingest`` with 1 and 2 workers
   on a generated sequence, in frames/s and MB/s of source files, against
   the baseline a user would otherwise write (``trimesh.load`` + PIL +
   ``np.savez_compressed`` per frame), measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr

from d3dfacs.io.bmp import write_bmp
from d3dfacs.io.obj import write_obj

from _results import add_result_arguments, command_line, result_name, write_result


def face_like_mesh(n_rows: int, n_cols: int, seed: int = 0):
    """A head-like grid surface in cylindrical UV: vertices (mm), uvs, faces.

    Scanner-like: positions carry 0.05 mm noise and are rounded to the 4
    decimals a 3dMD OBJ holds; UVs to 6 decimals.
    """
    rng = np.random.default_rng(seed)
    s, t = np.meshgrid(np.linspace(0.02, 0.98, n_cols), np.linspace(0.02, 0.98, n_rows))
    uvs = np.stack([s.ravel(), t.ravel()], 1)
    theta = (uvs[:, 0] - 0.5) * np.deg2rad(200)
    y = (uvs[:, 1] - 0.5) * 200.0
    r = 90 + 20 * np.exp(-(theta / 0.12) ** 2 - ((y + 5) / 22) ** 2)
    vertices = np.stack([r * np.sin(theta), y, r * np.cos(theta)], 1)
    vertices += rng.normal(0, 0.05, vertices.shape)
    index = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)
    order = rng.permutation(len(faces))  # scanners do not emit faces in grid order
    return np.round(vertices, 4), np.round(uvs, 6), faces[order]


def skin_texture(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """A photo-like skin texture: smooth shading, pores/sensor noise, dark features."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:rows, 0:cols] / np.array([rows, cols])[:, None, None]
    base = np.array([200, 150, 125], float)
    shade = 0.75 + 0.25 * np.cos((x - 0.5) * np.pi) * np.cos((y - 0.45) * 2.2)
    image = base * shade[..., None]
    for cx, cy, w in ((0.38, 0.42, 0.03), (0.62, 0.42, 0.03), (0.5, 0.72, 0.05)):
        image *= 1 - 0.6 * np.exp(-(((x - cx) / w) ** 2 + ((y - cy) / (w / 2)) ** 2))[..., None]
    blotch = rng.normal(0, 6, (rows // 16 + 1, cols // 16 + 1, 3))
    image += np.kron(blotch, np.ones((16, 16, 1)))[:rows, :cols]
    image += rng.normal(0, 2.5, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def codecs():
    from zarr.codecs import BloscCodec, ZstdCodec
    return {
        "none": None,
        "zstd-1": ZstdCodec(level=1),
        "zstd-3": ZstdCodec(level=3),
        "zstd-9": ZstdCodec(level=9),
        "blosc-lz4-shuffle": BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
        "blosc-zstd-shuffle": BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),
        "blosc-zstd1-bitshuffle": BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle"),
        "blosc-zstd1-bitshuffle-256k": BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle",
                                                  blocksize=1 << 18),
        "blosc-zstd1-bitshuffle-1m": BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle",
                                                blocksize=1 << 20),
        "blosc-zstd-bitshuffle": BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle"),
    }


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def measure_codec(root: Path, name: str, data: np.ndarray, chunks, compressor, frame_rows=None):
    target = root / name
    shutil.rmtree(target, ignore_errors=True)
    store = zarr.storage.LocalStore(target)
    start = time.perf_counter()
    array = zarr.create_array(store, shape=data.shape, dtype=data.dtype, chunks=chunks,
                              compressors=compressor, fill_value=0)
    array[...] = data
    write_s = time.perf_counter() - start
    stored = _dir_bytes(target)
    reopened = zarr.open_array(zarr.storage.LocalStore(target, read_only=True))
    rows = frame_rows or chunks[0]
    start = time.perf_counter()
    repeats = 5
    for i in range(repeats):
        offset = (i * rows) % max(1, data.shape[0] - rows + 1)
        reopened[offset:offset + rows]
    read_ms = (time.perf_counter() - start) / repeats * 1e3
    return {"bytes": stored, "ratio": data.nbytes / max(1, stored),
            "write_MBps": data.nbytes / 1e6 / write_s, "read_frame_ms": read_ms}


def codec_table(quick: bool) -> list[dict]:
    rows_px, cols_px = (256, 320) if quick else (1024, 1280)
    grid = (30, 60) if quick else (150, 200)
    n_frames = 4 if quick else 8
    textures = np.stack([skin_texture(rows_px, cols_px, seed=i) for i in range(n_frames)])
    meshes = [face_like_mesh(*grid, seed=i) for i in range(n_frames)]
    vertices = np.concatenate([m[0] for m in meshes]).astype(np.float32)
    uvs = np.concatenate([m[1] for m in meshes]).astype(np.float32)
    faces = np.concatenate([m[2] for m in meshes]).astype(np.int32)
    n_v, n_f = len(meshes[0][0]), len(meshes[0][2])
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for codec_name, codec in codecs().items():
            for label, data, chunks, frame_rows in (
                    ("texture 1 frame/chunk", textures, (1,) + textures.shape[1:], 1),
                    ("texture 4 frames/chunk", textures, (4,) + textures.shape[1:], 1),
                    ("vertices_mm f32", vertices, (87381, 3), n_v),
                    ("uvs f32", uvs, (131072, 2), n_v),
                    ("faces int32", faces, (87381, 3), n_f)):
                m = measure_codec(root, f"{codec_name}-{label.split()[0]}-{chunks[0]}", data,
                                  chunks, codec, frame_rows)
                results.append({"array": label, "codec": codec_name, **m})
    return results


def print_codec_table(results: list[dict]) -> None:
    print("\n1. Codecs and chunks (ratio = raw bytes / stored bytes; read = one frame)")
    print(f"{'array':24s} {'codec':22s} {'ratio':>6s} {'write MB/s':>10s} {'read ms/frame':>13s}")
    for r in results:
        print(f"{r['array']:24s} {r['codec']:22s} {r['ratio']:6.2f} {r['write_MBps']:10.0f} "
              f"{r['read_frame_ms']:13.2f}")


def make_raw(root: Path, n_frames: int, quick: bool) -> int:
    """One subject, one sequence of ``n_frames`` frames in D3DFACS layout."""
    rows_px, cols_px = (256, 320) if quick else (1024, 1280)
    grid = (30, 60) if quick else (150, 200)
    folder = root / "Joe" / "1+2"
    folder.mkdir(parents=True)
    for i in range(n_frames):
        vertices, uvs, faces = face_like_mesh(*grid, seed=i)
        write_obj(folder / f"1+2_{100 + i:03d}.obj", vertices, uvs, faces)
        write_bmp(folder / f"1+2_{100 + i:03d}.bmp", skin_texture(rows_px, cols_px, seed=i))
    (root / "facs_coding.csv").write_text("subject,sequence,peak_frame,codes\nJoe,1+2,101,1+2\n")
    return sum(f.stat().st_size for f in folder.iterdir())


def baseline(raw: Path, out: Path) -> float:
    """What a user would otherwise write: trimesh + PIL + np.savez_compressed per frame."""
    import trimesh
    from PIL import Image
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for obj in sorted((raw / "Joe" / "1+2").glob("*.obj")):
        mesh = trimesh.load(obj, process=False, maintain_order=True)
        image = np.asarray(Image.open(obj.with_suffix(".bmp")).convert("RGB"))
        np.savez_compressed(out / (obj.stem + ".npz"), vertices=mesh.vertices,
                            faces=mesh.faces, uvs=mesh.visual.uv, texture=image)
    return time.perf_counter() - start


def throughput_table(quick: bool, n_frames: int) -> list[dict]:
    from d3dfacs.ingest.ingest_raw import ingest
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "RAW"
        source_bytes = make_raw(raw, n_frames, quick)
        seconds = baseline(raw, Path(tmp) / "baseline")
        base_fps = n_frames / seconds
        results.append({"method": "baseline trimesh+PIL+savez", "seconds": seconds,
                        "fps": base_fps, "MBps": source_bytes / 1e6 / seconds, "ratio": 1.0})
        for workers in (1, 2):
            store = Path(tmp) / f"store{workers}"
            report = ingest(raw, store, workers=workers, progress=False)
            assert report.ingested == ["Joe/1+2"], report.summary()
            results.append({"method": f"d3dfacs ingest, {workers} worker(s)",
                            "seconds": report.seconds, "fps": report.frames_per_s,
                            "MBps": report.mb_per_s, "ratio": report.frames_per_s / base_fps})
        # One sequence can only use one worker; two sequences show the pool.
        shutil.copytree(raw / "Joe" / "1+2", raw / "Joe" / "1+2+4",
                        copy_function=shutil.copy)
        for p in (raw / "Joe" / "1+2+4").iterdir():
            p.rename(p.with_name(p.name.replace("1+2_", "1+2+4_")))
        for workers in (1, 2):
            store = Path(tmp) / f"two{workers}"
            report = ingest(raw, store, workers=workers, progress=False)
            results.append({"method": f"2 sequences, {workers} worker(s)",
                            "seconds": report.seconds, "fps": report.frames_per_s,
                            "MBps": report.mb_per_s, "ratio": report.frames_per_s / base_fps})
    return results


def print_throughput(results: list[dict], quick: bool, n_frames: int) -> None:
    size = "256x320, 1.8K vertices" if quick else "1024x1280, 30K vertices"
    print(f"\n2. Ingest throughput ({n_frames} frames per sequence, {size}; "
          f"ratio = frames/s over the baseline)")
    print(f"{'method':34s} {'seconds':>8s} {'frames/s':>9s} {'MB/s':>7s} {'ratio':>6s}")
    for r in results:
        print(f"{r['method']:34s} {r['seconds']:8.2f} {r['fps']:9.2f} {r['MBps']:7.1f} "
              f"{r['ratio']:6.2f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small frames, seconds")
    parser.add_argument("--frames", type=int, default=None, help="frames per sequence")
    parser.add_argument("--skip-codecs", action="store_true")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    n_frames = args.frames or (4 if args.quick else 6)
    print(f"bench_ingest ({'quick' if args.quick else 'paper-size'}), {os.cpu_count()} CPU(s), "
          f"python {sys.version.split()[0]}, zarr {zarr.__version__}")
    command = command_line(__file__, argv)
    size = "256x320, 1.8K vertices" if args.quick else "1024x1280, 30K vertices"
    if not args.skip_codecs:
        codec_rows = codec_table(args.quick)
        print_codec_table(codec_rows)
        write_result(result_name("ingest_codecs", args.quick),
                     [{"array": r["array"], "codec": r["codec"], "ratio": r["ratio"],
                       "write MB/s": r["write_MBps"], "read ms/frame": r["read_frame_ms"]}
                      for r in codec_rows],
                     command=command, meta={"frames": 4 if args.quick else 8, "size": size},
                     results_dir=args.results_dir)
    throughput = throughput_table(args.quick, n_frames)
    print_throughput(throughput, args.quick, n_frames)
    write_result(result_name("ingest_throughput", args.quick),
                 [{"method": r["method"], "seconds": r["seconds"], "frames/s": r["fps"],
                   "MB/s": r["MBps"], "ratio (frames/s over baseline)": r["ratio"]}
                  for r in throughput],
                 command=command, meta={"frames per sequence": n_frames, "size": size,
                                        "baseline": "trimesh + PIL + np.savez_compressed"},
                 results_dir=args.results_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
