"""Benchmark: time and disk size of one synthetic frame at tiny, small and paper size.

For each size it times, on one frame with a few active AUs:

- ``render``: sampling, deformation, two-pod triangulation, UVs, texture
  rendering (``d3dfacs.synth.render_frame``);
- ``write``: the OBJ, BMP and ground-truth files (``write_frame_files``);
- the baseline a user would otherwise reach for to write the same frame:
  ``trimesh`` OBJ export plus ``PIL`` BMP save (``write ratio`` = ours /
  baseline, below 1 means ours is faster);
- ``x real time``: generation time over the 1/60 s a 3dMD frame takes.

and reports the size on disk of one frame (OBJ+BMP, and the ground truth).
The subject's albedo is built once per size before timing (reported apart).

    .venv/bin/python benchmarks/bench_synth.py [--quick] [--repeats N]
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np

from _results import add_result_arguments, command_line, result_name, write_result


SIZES = {"tiny": (2000, (128, 160)), "small": (10000, (512, 640)), "paper": (30000, (1024, 1280))}
WEIGHTS = {12: 0.8, 25: 0.6, 26: 0.5, 1: 0.4}


def _baseline_write(frame, obj_path, bmp_path):
    import trimesh
    from PIL import Image
    scan = frame.scan
    uv_vertex = np.zeros((len(scan.vertices_mm), 2))
    uv_vertex[scan.faces_v.ravel()] = scan.uvs[scan.faces_vt.ravel()]
    mesh = trimesh.Trimesh(scan.vertices_mm, scan.faces_v, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv_vertex))
    mesh.export(obj_path, file_type="obj", include_texture=False)
    Image.fromarray(frame.texture).save(bmp_path)


def bench(size: str, repeats: int) -> dict:
    from d3dfacs.synth import make_subject, render_frame, write_frame_files
    from d3dfacs.synth.texture import albedo_resolution_mm, make_albedo
    n_vertices, resolution = SIZES[size]
    shape = make_subject("Joe", 0)
    t0 = time.perf_counter()
    albedo = make_albedo(shape, albedo_resolution_mm(resolution), 0)
    albedo_s = time.perf_counter() - t0
    render_frame(shape, WEIGHTS, n_vertices=n_vertices, resolution=resolution, albedo=albedo)
    render, write, base = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        paths = [os.path.join(tmp, name) for name in ("f.obj", "f.bmp", "f.npz", "b.obj", "b.bmp")]
        for i in range(repeats):
            t0 = time.perf_counter()
            frame = render_frame(shape, WEIGHTS, n_vertices=n_vertices, resolution=resolution,
                                 albedo=albedo, rng=np.random.default_rng(i))
            t1 = time.perf_counter()
            write_frame_files(frame, paths[0], paths[1], paths[2])
            t2 = time.perf_counter()
            _baseline_write(frame, paths[3], paths[4])
            t3 = time.perf_counter()
            render.append(t1 - t0)
            write.append(t2 - t1)
            base.append(t3 - t2)
        sizes = [os.path.getsize(p) / 1e6 for p in paths[:3]]
    r, w, b = (statistics.median(x) for x in (render, write, base))
    return {"size": size, "vertices": len(frame.scan.vertices_mm),
            "map": f"{resolution[0]}x{resolution[1]}", "albedo s": albedo_s, "render s": r,
            "write s": w, "frame s": r + w, "x real time": (r + w) * 60.0,
            "OBJ+BMP MB": sizes[0] + sizes[1], "GT MB": sizes[2],
            "baseline write s": b, "write ratio": w / b}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 repeat, tiny and small only")
    parser.add_argument("--repeats", type=int, default=3)
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    sizes = ["tiny", "small"] if args.quick else list(SIZES)
    repeats = 1 if args.quick else args.repeats
    rows = [bench(size, repeats) for size in sizes]
    import pandas as pd
    table = pd.DataFrame(rows).set_index("size")
    with pd.option_context("display.float_format", "{:.3f}".format, "display.width", 200):
        print(f"one synthetic frame, median of {repeats} (AUs {WEIGHTS})")
        print(table.to_string())
    write_result(result_name("synth", args.quick), rows, command=command_line(__file__, argv),
                 meta={"median of": repeats, "AUs": str(WEIGHTS),
                       "baseline": "trimesh OBJ export + PIL BMP save"},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
