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

from d3dfacs.registration.nicp import nicp
from d3dfacs.registration.rigid import icp_point_to_plane
from d3dfacs.testing import drop_disc, face_mesh, planted_deformation

OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "bench_nicp.json"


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
    truth = planted_deformation(v, f)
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
