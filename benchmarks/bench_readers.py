"""Raw-file reader speed against the libraries a user would otherwise call.

Generates, in a temporary folder, a 3dMD-like OBJ frame (30K vertices, 60K
faces, with a UV seam, ~3.6 MB), a 1024x1280 24-bit BMP texture and a
FLAME-sized binary PLY (5023 vertices, 9976 faces), then prints the median
time of each reader next to its baseline:

* OBJ: ``trimesh.load(path, process=False, maintain_order=True)``
* BMP: ``cv2.imread`` + ``cv2.cvtColor(BGR2RGB)``, and PIL
* PLY: ``trimesh.load(path, process=False)``

plus the raw ``open().read()`` of the same file, and the numba compile time
of ``read_obj`` (cold cache, measured in a subprocess) and its first-call
time with a warm cache.

Run: ``.venv/bin/python benchmarks/bench_readers.py [--quick]``
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np
import trimesh
from PIL import Image

from d3dfacs.io.bmp import read_bmp, write_bmp
from d3dfacs.io.obj import read_obj, write_obj
from d3dfacs.io.ply import read_ply, write_ply

from _results import add_result_arguments, command_line, result_name, write_result


def seam_cylinder(rows: int, cols: int, seed: int = 0):
    """A head-sized cylinder grid whose wrap-around column reuses the first
    column's vertices with its own texture coordinates (a UV seam)."""
    rng = np.random.default_rng(seed)
    angle, height = np.meshgrid(np.linspace(0, 2 * np.pi, cols, endpoint=False),
                                np.linspace(-120, 120, rows))
    vertices = np.stack([95 * np.sin(angle), height, 95 * np.cos(angle)], -1).reshape(-1, 3)
    vertices += rng.normal(0, 0.3, vertices.shape)
    grid = np.arange(rows * cols).reshape(rows, cols)
    wrapped = np.concatenate([grid, grid[:, :1]], axis=1)
    u, v = np.meshgrid(np.linspace(0, 1, cols + 1), np.linspace(0, 1, rows))
    uvs = np.stack([u, v], -1).reshape(-1, 2)
    uv_grid = np.arange(rows * (cols + 1)).reshape(rows, cols + 1)

    def triangles(g):
        a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, 1:].ravel(), g[1:, :-1].ravel()
        return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])

    return vertices, uvs, triangles(wrapped), triangles(uv_grid)


def median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def read_raw(path):
    with open(path, "rb") as f:
        return f.read()


def compile_times(obj_path: str) -> tuple[float, float]:
    """First-call seconds of read_obj with a cold and then a warm numba cache."""
    code = ("import time; from d3dfacs.io.obj import read_obj; t = time.perf_counter(); "
            f"read_obj({obj_path!r}); print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        run = lambda: float(subprocess.run(  # noqa: E731
            [sys.executable, "-c", code], env=env, check=True, capture_output=True,
            text=True).stdout.strip())
        return run(), run()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller OBJ")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    repeats = 5 if args.quick else 21
    slow_repeats = 3 if args.quick else 7
    rows, cols = (75, 200) if args.quick else (150, 200)

    with tempfile.TemporaryDirectory() as folder:
        obj_path = os.path.join(folder, "frame.obj")
        vertices, uvs, faces_v, faces_vt = seam_cylinder(rows, cols)
        write_obj(obj_path, vertices, uvs, faces_v, faces_vt, mtllib="frame.mtl")
        bmp_path = os.path.join(folder, "frame.bmp")
        texture = np.random.default_rng(1).integers(0, 256, (1024, 1280, 3), dtype=np.uint8)
        write_bmp(bmp_path, texture)
        ply_path = os.path.join(folder, "flame.ply")
        rng = np.random.default_rng(2)
        write_ply(ply_path, rng.normal(0, 0.1, (5023, 3)), rng.integers(0, 5023, (9976, 3)))

        cold, warm = compile_times(obj_path)
        mesh = read_obj(obj_path)
        reference = trimesh.load(obj_path, process=False, maintain_order=True)
        same = (np.array_equal(mesh.vertices, reference.vertices)
                and np.array_equal(mesh.faces_v, reference.faces))
        read_bmp(bmp_path)
        read_ply(ply_path)

        def pil():
            with Image.open(bmp_path) as image:
                return np.asarray(image.convert("RGB"))

        results = []  # (file, reader, ms, baseline ms)
        obj_mb = os.path.getsize(obj_path) / 1e6
        t_trimesh = median_ms(lambda: trimesh.load(obj_path, process=False,
                                                   maintain_order=True), slow_repeats)
        results += [
            (f"OBJ {len(vertices)} v, {len(faces_v)} f, {obj_mb:.1f} MB", "trimesh.load (baseline)",
             t_trimesh, t_trimesh),
            ("", "d3dfacs read_obj", median_ms(lambda: read_obj(obj_path), repeats), t_trimesh),
            ("", "raw file read", median_ms(lambda: read_raw(obj_path), repeats), t_trimesh),
        ]
        t_cv2 = median_ms(lambda: cv2.cvtColor(cv2.imread(bmp_path), cv2.COLOR_BGR2RGB),
                          repeats)
        results += [
            ("BMP 1024x1280 24-bit", "cv2.imread+cvtColor (baseline)", t_cv2, t_cv2),
            ("", "d3dfacs read_bmp", median_ms(lambda: read_bmp(bmp_path), repeats), t_cv2),
            ("", "PIL open+convert", median_ms(pil, repeats), t_cv2),
            ("", "raw file read", median_ms(lambda: read_raw(bmp_path), repeats), t_cv2),
        ]
        t_ply = median_ms(lambda: trimesh.load(ply_path, process=False), repeats)
        results += [
            ("PLY 5023 v, 9976 f binary", "trimesh.load (baseline)", t_ply, t_ply),
            ("", "d3dfacs read_ply", median_ms(lambda: read_ply(ply_path), repeats), t_ply),
            ("", "raw file read", median_ms(lambda: read_raw(ply_path), repeats), t_ply),
        ]

    print(f"{'file':34s} {'reader':32s} {'median ms':>10s} {'speed-up':>9s}")
    for name, reader, ms, baseline in results:
        print(f"{name:34s} {reader:32s} {ms:10.2f} {baseline / ms:8.1f}x")
    print(f"\nread_obj first call: {cold:.2f} s with a cold numba cache (compile), "
          f"{warm:.3f} s with a warm cache")
    print(f"read_obj vertices and faces equal to trimesh's: {same}")
    table = []
    for name, reader, ms, baseline in results:
        table.append({"file": name or table[-1]["file"], "reader": reader, "median ms": ms,
                      "speed-up vs baseline": baseline / ms})
    write_result(result_name("readers", args.quick),
                 {"readers": table,
                  "read_obj compile": [{"cold numba cache s": cold, "warm cache s": warm,
                                        "vertices and faces equal to trimesh's": same}]},
                 command=command_line(__file__, argv),
                 meta={"repeats": repeats, "slow repeats": slow_repeats},
                 results_dir=args.results_dir)
    print("load average during the run: " + " ".join(f"{x:.1f}" for x in os.getloadavg())
          + f" on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
