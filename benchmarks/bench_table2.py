"""The paper's Table 2 on the synthetic ``table2`` preset, over several corpus seeds.

For each seed: ``d3dfacs synth`` (preset ``table2``, ``--difficulty paper``
by default), ingest with ground truth, Step 1 and the five Step-2 methods;
then ``evaluate_seeds`` over the seeds. Prints Table 2 beside the paper's
with 95% CIs over seeds, the two reference rows (no registration, similarity
oracle), the calibration test (each method's median over the 8 rows against
the paper's median; AAM-TPS < LK on how many rows, how many significant),
and the difficulty measures per row; writes the same as CSV in ``OUT``.

Run (2 shared cores; ``docs/evaluation.md`` gives a measured run time)::

    nice -n 10 .venv/bin/python benchmarks/bench_table2.py --out /tmp/bench_table2 \\
        --seeds 3 --resolution 512x640 --frames 40

The paper size (``--resolution 1024x1280 --frames 65 --vertices 30000``) is
the default of the preset; it takes hours on 2 cores.

``--ablate`` measures what each mechanism of ``paper`` does instead: one
seed per variant (``easy``, ``paper``, ``hard``, and ``paper`` with one
mechanism switched off), Step 2 by lk, lk_tps and aam_tps, each method's median over
the 8 rows and the median difficulty measures.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from d3dfacs.evaluation.evaluate import evaluate_seeds
from d3dfacs.evaluation.report import LABELS, calibration
from d3dfacs.evaluation.seeds import ci_text
from d3dfacs.evaluation.tracking import TABLE2_METHODS, paper_table2
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.synth import generate_corpus
from d3dfacs.transforms import run

from _results import add_result_arguments, command_line, result_name, write_result


STEPS = ("rasterise", "lk", "lk_tps", "aam_tps", "aam_flow", "aam_dense")
ABLATION_STEPS = ("rasterise", "lk", "lk_tps", "aam_tps")


def ablations() -> dict:
    """``easy``, ``paper``, and ``paper`` without each of its mechanisms."""
    from dataclasses import replace
    from d3dfacs.synth.difficulty import DIFFICULTIES
    paper = DIFFICULTIES["paper"]
    off = {"timing": dict(per_au_timing=False), "amplitudes": dict(published_amplitudes=False),
           "occlusion": dict(occlusion=False), "specular+seam": dict(specular=0.0, pod_gain=0.0),
           "blinks": dict(blink_per_min=0.0), "annotator_frames": dict(annotator_frames=False)}
    out = {"easy": DIFFICULTIES["easy"], "paper": paper, "hard": DIFFICULTIES["hard"]}
    out.update({f"paper-no-{k}": replace(paper, name=f"paper-no-{k}", **v) for k, v in off.items()})
    return out


def build_seed(root: Path, seed: int, args, timings: dict, difficulty=None,
               steps=STEPS) -> Store:
    """Synthesise, ingest and register one corpus seed (skips what exists)."""
    raw, url = root / "raw", root / "store"
    started = time.perf_counter()
    if not (raw / "facs_coding.csv").exists():
        generate_corpus(raw, preset="table2", seed=seed,
                        difficulty=difficulty or args.difficulty,
                        n_frames=args.frames, resolution=args.resolution,
                        n_vertices=args.vertices, workers=args.workers, progress=False)
    timings["synth"] = timings.get("synth", 0.0) + time.perf_counter() - started
    started = time.perf_counter()
    if not (root / "store").exists():
        ingest(raw, url, with_groundtruth=True, workers=args.workers, progress=False)
    timings["ingest"] = timings.get("ingest", 0.0) + time.perf_counter() - started
    store = Store.open(str(url), mode="r+")
    for step in steps:
        started = time.perf_counter()
        report = run(store, step, workers=args.workers, progress=False)
        timings[step] = timings.get(step, 0.0) + time.perf_counter() - started
        print(f"  seed {seed}: {report.summary_line()}", flush=True)
    return store.refresh()


def table2_text(tables: dict) -> pd.DataFrame:
    """Table 2: mean [95% CI] over seeds per method, the paper's beside it."""
    summary = tables["table2_seeds"]
    paper = paper_table2().set_index("sequence")
    rows = []
    for combo in paper.index:
        part = summary[summary["combo"] == combo].set_index("method")
        row = {"AU sequence": combo}
        for method in TABLE2_METHODS:
            r = part.loc[method] if method in part.index else None
            row[LABELS[method]] = "-" if r is None else ci_text(r["mean"], r["ci_low"],
                                                               r["ci_high"])
        row["AAM-TPS (paper)"] = paper.loc[combo, "aam_tps_px"]
        row["LK (paper)"] = paper.loc[combo, "lk_px"]
        rows.append(row)
    return pd.DataFrame(rows)


def ordering_count(tables: dict) -> tuple[int, int, int]:
    """Rows where AAM-TPS < LK (mean over seeds), of them significant, rows."""
    order = tables["orderings_table2"]
    pair = order[((order["lower"] == "aam_tps") & (order["higher"] == "lk"))
                 | ((order["lower"] == "lk") & (order["higher"] == "aam_tps"))]
    below = pair[pair["lower"] == "aam_tps"]
    return int(len(below)), int(below["significant"].sum()), int(len(pair))


def run_ablation(args, out: Path, argv=None) -> int:
    """One seed per mechanism variant: medians over the 8 rows (px@1024)."""
    from d3dfacs.evaluation import evaluate
    rows = []
    variants = ablations()
    chosen = args.variants.split(",") if args.variants else list(variants)
    unknown = sorted(set(chosen) - set(variants))
    if unknown:
        raise SystemExit(f"bench_table2: unknown variants {unknown}; choose from "
                         f"{', '.join(variants)}")
    for name in chosen:
        level = variants[name]
        timings: dict = {}
        store = build_seed(out / name, 0, args, timings, difficulty=level,
                           steps=ABLATION_STEPS)
        result = evaluate(store, methods="lk,lk_tps,aam_tps", out=out / name / "report",
                          frame_step=args.frame_step, figure4_sequences=0, overwrite=True)
        t2 = result.tables["table2"]
        diff = result.tables["difficulty"]
        rows.append({"variant": name, **{f"median_{m}_px": float(t2[f"{m}_px_1024"].median())
                                         for m in ("aam_tps", "lk", "lk_tps", "identity",
                                                   "similarity_oracle")},
                     "aam_below_lk_rows": int((t2["aam_tps_px_1024"] < t2["lk_px_1024"]).sum()),
                     "nonrigid_px": float(diff["nonrigid_px_1024"].median()),
                     "rigid_px": float(diff["rigid_px_1024"].median()),
                     "outside_span": float(diff["outside_span_share"].median()),
                     "seconds": sum(timings.values())})
        print(pd.DataFrame(rows[-1:]).to_string(index=False, float_format="%.2f"), flush=True)
    table = pd.DataFrame(rows)
    print("\n## Ablation: median over the 8 Table-2 rows (px@1024), one seed each")
    print(table.to_string(index=False, float_format="%.2f"))
    table.to_csv(out / "ablation.csv", index=False)
    write_result(result_name("table2_ablation", args.quick), table,
                 command=command_line(__file__, argv), meta=_meta(args, seeds="0"),
                 results_dir=args.results_dir)
    return 0


def _meta(args, **extra) -> dict:
    return {"preset": "table2", "difficulty": args.difficulty,
            "UV map": f"{args.resolution[0]}x{args.resolution[1]}", "frames": args.frames,
            "vertices": args.vertices, "frame step": args.frame_step, **extra}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="/tmp/bench_table2", help="work and output folder")
    parser.add_argument("--seeds", type=int, default=3, help="corpus seeds (default 3)")
    parser.add_argument("--difficulty", default="paper", help="easy, paper or hard")
    parser.add_argument("--resolution", default="1024x1280", help="UV map ROWSxCOLS")
    parser.add_argument("--frames", type=int, default=65, help="frames per sequence")
    parser.add_argument("--vertices", type=int, default=30000, help="vertices per mesh")
    parser.add_argument("--frame-step", type=int, default=2,
                        help="dense error on every N-th frame (default 2)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--ablate", action="store_true",
                        help="one seed per mechanism variant instead (see above)")
    parser.add_argument("--variants", default=None,
                        help="with --ablate: comma-separated variants (default all)")
    parser.add_argument("--quick", action="store_true",
                        help="2 seeds, 128x160, 12 frames, 2000 vertices, dense error every 3rd")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.resolution, args.frames, args.vertices, args.frame_step = (
            2, "128x160", 12, 2000, 3)
    args.resolution = tuple(int(v) for v in args.resolution.lower().split("x"))
    out = Path(args.out)
    if args.ablate:
        return run_ablation(args, out, argv)
    started = time.perf_counter()
    timings: dict = {}
    print(f"# bench_table2: table2 preset, difficulty {args.difficulty}, {args.seeds} seeds, "
          f"{args.resolution[0]}x{args.resolution[1]}, {args.frames} frames, "
          f"~{args.vertices} vertices", flush=True)
    stores = [build_seed(out / f"seed{seed}", seed, args, timings) for seed in range(args.seeds)]
    phase = time.perf_counter()
    result = evaluate_seeds(stores, out=out / "report", frame_step=args.frame_step,
                            figure4_sequences=1, overwrite=True, progress=False)
    timings["evaluate"] = time.perf_counter() - phase
    tables = result.tables
    table = table2_text(tables)
    cal = calibration(tables["table2_seeds"], paper_table2(), tables["orderings_table2"])
    below, significant, n_rows = ordering_count(tables)
    difficulty = tables["difficulty_seeds"]
    head = tables["headline_seeds"]

    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 20)
    print("\n## Table 2: mean landmark error px@1024, mean [95% CI] over seeds "
          "(annotated frames excluded)")
    print(table.to_string(index=False))
    print("\n## Calibration (median over the 8 rows vs the paper's median)")
    print(cal[["method", "median_ours_px", "median_paper_px", "ratio",
               "within_half_to_double"]].to_string(index=False, float_format="%.2f"))
    print(f"AAM-TPS < LK on {below}/{n_rows} rows ({significant} significant, paired t over "
          f"seeds, p < 0.05)")
    print("\n## Headline, mean [95% CI] over seeds")
    for measure in head["measure"].unique():
        part = head[head["measure"] == measure]
        print(f"{measure}: " + "; ".join(
            f"{LABELS.get(r.method, r.method)} {ci_text(r.mean, r.ci_low, r.ci_high, 3)}"
            for r in part.itertuples(index=False)))
    print("\n## Difficulty per row (mean over seeds; px@1024)")
    print(difficulty.to_string(index=False, float_format="%.3f"))
    total = time.perf_counter() - started
    timings["total"] = total
    print("\n## Time (s, this machine): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    table.to_csv(out / "table2_bench.csv", index=False)
    cal.to_csv(out / "calibration.csv", index=False)
    pd.DataFrame([timings]).to_csv(out / "timings.csv", index=False)
    headline = [{"measure": r.measure, "method": LABELS.get(r.method, r.method),
                 "mean [95% CI] over seeds": ci_text(r.mean, r.ci_low, r.ci_high, 3)}
                for r in head.itertuples(index=False)]
    write_result(result_name("table2", args.quick),
                 {"Table 2: mean landmark error px@1024, mean [95% CI] over seeds "
                  "(annotated frames excluded)": table,
                  "calibration (median over the 8 rows vs the paper's median)":
                  cal[["method", "median_ours_px", "median_paper_px", "ratio",
                       "within_half_to_double"]],
                  "order": [{"AAM-TPS < LK rows": below, "significant (paired t, p < 0.05)":
                             significant, "rows": n_rows}],
                  "headline": headline,
                  "difficulty per row (mean over seeds, px@1024)": difficulty,
                  "time (s)": [timings]},
                 command=command_line(__file__, argv), meta=_meta(args, seeds=args.seeds),
                 results_dir=args.results_dir)
    print(f"CSV: {out / 'table2_bench.csv'}, {out / 'calibration.csv'}, "
          f"{out / 'report'}/*.csv; report {result.report_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
