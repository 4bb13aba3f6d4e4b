"""Steps 3-6 against ground truth, by Step 3's ``refine``, across and within subjects.

For each difficulty and seed, a small corpus (2 subjects x 3 sequences x
4 frames, 256x320 UV maps, ``lk`` for Step 2: neutral frames do not depend
on it) is ingested with ground truth and run through Steps 3-5 once per
``refine`` (``rigid3d``, the default; ``dense``, 0.2's default; ``none``,
the paper's), then scored by
:func:`d3dfacs.evaluation.groundtruth_steps.groundtruth_steps`. The table is
the mean and 95% t interval over seeds of every summary measure (Step 3
inside / outside the hull and per feature region, Step 4 vertex error,
Step 5 pose, Step 6 LOSO generalisation and specificity at k = 16).

    python benchmarks/bench_step3_across.py --seeds 0 1 2 --refines rigid3d dense --work /tmp/bsa

About 2 CPU-min per (difficulty, seed, refine) at this size.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pandas as pd

from _results import add_result_arguments, command_line, result_name, write_result
from d3dfacs.evaluation.groundtruth_steps import groundtruth_steps
from d3dfacs.evaluation.seeds import mean_ci
from d3dfacs.store import Store
from d3dfacs.testing import build_corpus, build_store, run_steps

REFINES = ("rigid3d", "dense", "none")
CORPUS = dict(preset="small", subjects=2, sequences=["26", "12+10", "1+4+15"], n_frames=4,
              resolution=(256, 320), n_vertices=4000)


def one_run(work: Path, difficulty: str, seed: int, refine: str) -> pd.DataFrame:
    base = work / f"{difficulty}-{seed}"
    if not (base / "store" / "catalog").exists():
        shutil.rmtree(base, ignore_errors=True)
        build_corpus(base / "raw", workers=2, seed=seed, difficulty=difficulty, **CORPUS)
        build_store(base / "raw", base / "store", steps=["rasterise", "lk"],
                    with_groundtruth=True, workers=2)
    url = work / f"{difficulty}-{seed}-{refine}"
    shutil.rmtree(url, ignore_errors=True)
    shutil.copytree(base / "store", url)
    run_steps(url, [("register_global", {"method": "lk", "refine": refine}),
                    ("sample_meshes", {"method": "lk"}), ("procrustes", {"method": "lk"})],
              workers=2)
    store = Store.open(url)
    summary = groundtruth_steps(store, store.table("sequences"), "lk", frame_step=4).summary()
    shutil.rmtree(url)
    return summary.assign(difficulty=difficulty, seed=seed, refine=refine)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--difficulties", nargs="+", default=["paper", "hard"])
    parser.add_argument("--refines", nargs="+", default=list(REFINES), choices=REFINES)
    parser.add_argument("--work", default="bench-step3-across")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    work = Path(args.work)
    rows = pd.concat([one_run(work, d, s, r) for d in args.difficulties for s in args.seeds
                      for r in args.refines], ignore_index=True)
    table = []
    for (difficulty, step, measure, relation), part in rows.groupby(
            ["difficulty", "step", "measure", "relation"], sort=False):
        row = {"difficulty": difficulty, "step": step, "measure": measure, "relation": relation}
        for refine in args.refines:
            m, lo, hi = mean_ci(part[part["refine"] == refine]["value"])
            row[f"refine={refine}"] = f"{m:.3f} [{lo:.3f}, {hi:.3f}]"
        table.append(row)
    print(pd.DataFrame(table).to_string(index=False))
    write_result(result_name("bench_step3_across"), table, command=command_line(__file__, argv),
                 meta={"seeds": args.seeds, "difficulties": args.difficulties, "corpus": CORPUS,
                       "step2": "lk", "statistic": "mean [95% t interval] over seeds"},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
