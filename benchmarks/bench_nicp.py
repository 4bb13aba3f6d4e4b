"""Time and error of ``nicp`` on a registered-mesh-sized face, against rigid ICP.

Generates a height-field face (the one of ``tests/test_rigid.py``) on a grid
of ``--spacing`` mm (1.2 mm: about 18K vertices, the size of a registered
D3DFACS mesh), plants the smooth deformation of ``tests/test_nicp.py``
(bumps of 3-5 mm along the normal, broad bumps and a bend in depth), cuts a
disc of faces from each side, and registers the source onto the target
twice: with rigid point-to-plane ICP (the baseline) and with ``nicp``. It
prints, and writes to ``docs/results/bench_nicp.json``, the seconds per
call and the vertex error against the planted positions (mean, 95th
percentile and max over the valid vertices, mm), with the ratios of NICP
to ICP.

    nice -n 10 .venv/bin/python benchmarks/bench_nicp.py --spacing 1.2
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import trimesh

from d3dfacs.registration.nicp import nicp
from d3dfacs.registration.rigid import icp_point_to_plane

OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "bench_nicp.json"

#: Nose, brows, eye sockets, cheeks, lips, chin: (x, y, amplitude mm, sigma mm).
FEATURES = [(0, 5, 18, 10), (-30, 35, 5, 9), (30, 35, 5, 9), (-30, 22, -7, 10),
            (30, 22, -7, 10), (-40, -15, 6, 14), (40, -15, 6, 14), (0, -38, 5, 7),
            (0, -50, 4, 6), (0, -72, 8, 12)]


def face_mesh(spacing: float) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(-70, 70 + 1e-9, spacing), np.arange(-90, 90 + 1e-9, spacing))
    z = 50 * np.sqrt(np.clip(1 - (x / 110) ** 2 - (y / 140) ** 2, 0.05, 1))
    for cx, cy, a, s in FEATURES:
        z += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))
    idx = np.arange(x.size).reshape(x.shape)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    faces = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces


def deform(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    normals = trimesh.Trimesh(v, f, process=False).vertex_normals
    x, y, _ = v.T

    def bump(cx, cy, a, s):
        return a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))

    along_normal = bump(25, -30, 5, 18) + bump(-30, 10, -4, 20) + bump(0, 50, 3, 15)
    depth = 0.6 * (bump(25, -30, 5, 30) + bump(-30, 10, -4, 30) + 3 * (x / 70) ** 2)
    return v + along_normal[:, None] * normals + depth[:, None] * [0.0, 0.0, 1.0]


def drop_disc(v, f, centre, radius):
    centroid = v[f].mean(axis=1)[:, :2]
    return f[np.linalg.norm(centroid - np.asarray(centre), axis=1) > radius]


def errors_mm(estimate: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict:
    d = np.linalg.norm(estimate - truth, axis=1)[valid]
    return {"mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)),
            "max_mm": float(d.max())}


def write_result(record: dict, path: Path = OUT) -> None:
    """Write one benchmark record as JSON (the directory is made if needed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing", type=float, default=1.2, help="grid spacing, mm")
    parser.add_argument("--out", type=Path, default=OUT, help="JSON result file")
    args = parser.parse_args(argv)

    v, f = face_mesh(args.spacing)
    truth = deform(v, f)
    src_faces = drop_disc(v, f, (-25, 30), 15)
    tgt_faces = drop_disc(v, f, (20, -10), 18)
    referenced = np.isin(np.arange(len(v)), src_faces)

    # Wall and CPU seconds: on a shared machine the CPU time is the steadier.
    start, cpu = time.perf_counter(), time.process_time()
    rigid = icp_point_to_plane(v, src_faces, truth, tgt_faces)
    icp_s, icp_cpu = time.perf_counter() - start, time.process_time() - cpu
    start, cpu = time.perf_counter(), time.process_time()
    result = nicp(v, src_faces, truth, tgt_faces)
    nicp_s, nicp_cpu = time.perf_counter() - start, time.process_time() - cpu

    valid = result.valid
    icp_err = errors_mm(rigid.apply(v), truth, valid)
    nicp_err = errors_mm(result.vertices, truth, valid)
    none_err = errors_mm(v, truth, valid)
    record = {
        "benchmark": "bench_nicp",
        "n_vertices": int(len(v)), "n_source_faces": int(len(src_faces)),
        "n_target_faces": int(len(tgt_faces)), "spacing_mm": args.spacing,
        "valid_fraction": float(valid.mean()),
        "referenced_fraction": float(referenced.mean()),
        "nicp": {"seconds": nicp_s, "cpu_seconds": nicp_cpu, "solves": int(result.n_iterations),
                 "residual_mm": result.residual_mm, **nicp_err},
        "icp_baseline": {"seconds": icp_s, "cpu_seconds": icp_cpu,
                         "iterations": int(rigid.n_iterations),
                         "converged": bool(rigid.converged), **icp_err},
        "no_registration": none_err,
        "ratio_nicp_to_icp": {"seconds": nicp_s / icp_s, "cpu_seconds": nicp_cpu / icp_cpu,
                              "mean_error": nicp_err["mean_mm"] / icp_err["mean_mm"]},
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    print(json.dumps(record, indent=2))
    write_result(record, args.out)
    return record


if __name__ == "__main__":
    main()
