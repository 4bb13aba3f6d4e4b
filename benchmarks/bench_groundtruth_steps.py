"""Steps 3-6 against ground truth: Step 3 with and without the dense refinement.

For each store (made by ``bench_registration_methods.py``: the ``table2``
preset at paper difficulty, one store per seed, Step 2 already run), runs
``register_global`` (``refine=none``, the paper's one TPS, then
``refine=dense``), ``sample_meshes`` and ``procrustes`` for ``--method``, and
scores them with :func:`d3dfacs.evaluation.groundtruth_steps.groundtruth_steps`.
Prints the Step 3 dense error (mm) within / across subjects, inside / outside
the landmark hull, at neutral / all frames, and Steps 4-6, as the mean over
stores with the 95% t interval.

    nice -n 10 .venv/bin/python benchmarks/bench_groundtruth_steps.py \\
        bench-methods/seed0/store bench-methods/seed1/store bench-methods/seed2/store
"""
from __future__ import annotations

import argparse

import pandas as pd

from d3dfacs.evaluation.groundtruth_steps import groundtruth_steps
from d3dfacs.evaluation.seeds import mean_ci
from d3dfacs.store import Store
from d3dfacs.transforms import run

from _results import add_result_arguments, command_line, result_name, write_result


def one_store(url: str, method: str, refine: str, frame_step: int) -> pd.DataFrame:
    store = Store.open(url, mode="r+")
    for step in ("register_global", "sample_meshes", "procrustes"):
        params = {"method": method, **({"refine": refine} if step == "register_global" else {})}
        report = run(store, step, params=params, progress=False)
        if report.failed:
            raise SystemExit(f"{url}: {step} failed: {report.failed}")
    result = groundtruth_steps(store.refresh(), store.table("sequences"), method,
                               frame_step=frame_step)
    return result.summary().assign(refine=refine, store=url)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stores", nargs="+")
    parser.add_argument("--method", default="aam_dense")
    parser.add_argument("--frame-step", type=int, default=4)
    parser.add_argument("--csv", default=None, help="also write the per-store rows here")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    rows = pd.concat([one_store(url, args.method, refine, args.frame_step)
                      for refine in ("none", "dense") for url in args.stores], ignore_index=True)
    if args.csv:
        rows.to_csv(args.csv, index=False)
    print(f"# Steps 3-6 of {args.method} vs ground truth, {len(args.stores)} stores "
          "(mean [95% CI] over stores)\n")
    print("| step | measure | relation | refine=none | refine=dense |\n|---|---|---|---|---|")
    table = []
    for (step, measure, relation), part in rows.groupby(["step", "measure", "relation"],
                                                        sort=False):
        cells = []
        for refine in ("none", "dense"):
            m, lo, hi = mean_ci(part[part["refine"] == refine]["value"])
            cells.append(f"{m:.3f} [{lo:.3f}, {hi:.3f}]")
        print(f"| {step} | {measure} | {relation} | {cells[0]} | {cells[1]} |")
        table.append({"step": step, "measure": measure, "relation": relation,
                      "refine=none": cells[0], "refine=dense": cells[1]})
    write_result("groundtruth_steps", table, command=command_line(__file__, argv),
                 meta={"method": args.method, "stores": len(args.stores),
                       "frame step": args.frame_step, "interval": "mean [95% t] over stores"},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
