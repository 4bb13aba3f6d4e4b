"""The AU baseline on the dynamic model's parameters vs the AAM landmarks, same folds.

Reproduces the demo's AU-recognition step (``d3dfacs demo``: ``small``
preset, ``paper`` difficulty, ``kfold:3`` subject-disjoint over AUs coded in
3+ sequences, ``apex:2`` frames) on a store, for every feature source in
``--features`` and every ``components`` rule in ``--components``, with the
same classifier (:func:`d3dfacs.splits.baseline.run_baseline`) and the same folds
(the fold assignment depends on the labels only, checked equal). Prints per
source and rule the mean F1 over AUs with its 95% Student-t interval over
the folds (each fold's mean over its AUs), the per-AU F1 table, the chosen
PCA sizes, and the paired t-test over folds against the first source.

The first two sources are the demo's (``DEMO_FEATURES``: the AU model's
b_X; ``COMPARISON_FEATURES``: the AAM-TPS landmarks); ``model:default`` is
Step 6's default model (98% of the variance: 4 components on this corpus).

Reference rows: ``chance`` (the all-positive predictor's F1 per AU) and
``groundtruth-landmarks@neutral`` (the corpus's true 3D landmarks: features
without tracking or registration error, an upper reference).

    nice -n 10 .venv/bin/python benchmarks/bench_au_baseline.py --prepare \\
        --out bench_out/demo --frames 18

``--prepare`` synthesises and ingests the demo corpus into ``OUT/raw``,
``OUT/store`` if missing and runs the steps the features need (rasterise,
aam_tps, aam_dense, register_global, sample_meshes, procrustes,
build_model, then the demo's AU model ``build_au_model``); the other Step-2
methods and the evaluation report of the full demo are skipped (they do not
change these features).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from d3dfacs.splits.baseline import run_baseline
from d3dfacs.demo import COMPARISON_FEATURES, DEMO_FEATURES, build_au_model, splits_protocol
from d3dfacs.evaluation.seeds import mean_ci, paired_p
from d3dfacs.splits import make_splits
from d3dfacs.store import Store

from _results import add_result_arguments, command_line, result_name, write_result


FEATURES = (DEMO_FEATURES, COMPARISON_FEATURES, "model:default@neutral",
            "landmarks:aam_dense@neutral", "groundtruth-landmarks@neutral")
STEPS = ("rasterise", "aam_tps", "aam_dense", "register_global", "sample_meshes", "procrustes",
         "build_model")


def prepare(out: Path, frames: int, seed: int, workers: int) -> Store:
    from d3dfacs.ingest.ingest_raw import ingest
    from d3dfacs.synth import generate_corpus
    from d3dfacs.transforms import run
    raw, url = out / "raw", out / "store"
    if not (raw / "facs_coding.csv").exists():
        generate_corpus(raw, preset="small", seed=seed, n_frames=frames, difficulty="paper",
                        progress=False, workers=workers)
    if not url.exists():
        ingest(raw, url, with_groundtruth=True, progress=False, workers=workers)
    store = Store.open(url, mode="r+")
    for step in STEPS:
        started = time.perf_counter()
        report = run(store, step, workers=workers, progress=False)
        print(f"{step}: {time.perf_counter() - started:.0f} s", flush=True)
        if report.failed:
            raise SystemExit(f"{step} failed on {report.failed}")
    started = time.perf_counter()
    build_au_model(store, workers=workers)
    print(f"build_model (AU model): {time.perf_counter() - started:.0f} s", flush=True)
    return store.refresh()


def per_fold_means(per_fold: pd.DataFrame) -> pd.Series:
    """Each fold's mean F1 over the AUs defined there."""
    return per_fold.groupby("fold")["f1"].mean()


def markdown_table(frame: pd.DataFrame) -> str:
    """A DataFrame as a markdown table (floats to 3 decimals; NaN as '-')."""
    def cell(v):
        if isinstance(v, (float, np.floating)):
            return "-" if not np.isfinite(v) else f"{v:.3f}"
        return str(v)
    head = ["AU"] + [str(c) for c in frame.columns]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows += ["| " + " | ".join([str(i)] + [cell(v) for v in r]) + " |"
             for i, r in zip(frame.index, frame.itertuples(index=False))]
    return "\n".join(rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="bench_out/demo")
    parser.add_argument("--prepare", action="store_true")
    parser.add_argument("--frames", type=int, default=18)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--features", default=",".join(FEATURES))
    parser.add_argument("--components", default="cv,all")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    out = Path(args.out)
    store = prepare(out, args.frames, args.seed, args.workers) if args.prepare else \
        Store.open(out / "store")
    protocol, min_count = splits_protocol(store.table("subjects"))
    sources = args.features.split(",")
    rules = [r if r in ("cv", "all") else int(r) for r in args.components.split(",")]
    tables, folds, labels = {}, {}, None
    for source in sources:
        directory = out / f"splits_{source.replace(':', '_').replace('@', '_')}"
        result = make_splits(store, protocol, out=directory, features=source, frames="apex:2",
                             min_count=min_count, overwrite=True)
        assignment = result.labels[["sequence_id", "frame", "fold"]].reset_index(drop=True)
        if labels is None:
            labels = assignment
        elif not labels.equals(assignment):
            raise SystemExit(f"{source}: different rows or folds from {sources[0]}")
        for rule in rules:
            started = time.perf_counter()
            summary = run_baseline(directory, components=rule, write=rule == rules[0],
                                   overwrite=True)
            tables[(source, rule)] = summary.set_index("au")
            folds[(source, rule)] = per_fold_means(summary.attrs["per_fold"])
            ks = summary.attrs["per_fold"].groupby("fold")["n_components"].first().tolist()
            print(f"{source} components={rule}: mean F1 {summary.set_index('au').at['mean', 'f1']:.3f}"
                  f" (k per fold {ks}, {time.perf_counter() - started:.1f} s)", flush=True)
    first = next(iter(tables.values()))
    lines = [f"# AU baseline, {protocol}, apex:2, {len(labels)} rows, {len(first) - 1} AUs",
             "", "| features | components | mean F1 [95% t over folds] | mean AUC | "
             "per-fold mean F1 | p vs first (paired over folds) |", "|---|---|---|---|---|---|"]
    reference = folds[(sources[0], rules[0])]
    rows = []
    for (source, rule), table in tables.items():
        m, lo, hi = mean_ci(folds[(source, rule)].to_numpy())
        p = paired_p(folds[(source, rule)].to_numpy(), reference.to_numpy())
        lines.append(f"| {source} | {rule} | {table.at['mean', 'f1']:.3f} [{lo:.3f}, {hi:.3f}] | "
                     f"{table.at['mean', 'auc']:.3f} | "
                     + ", ".join(f"{v:.3f}" for v in folds[(source, rule)]) + f" | {p:.3f} |")
        rows.append({"features": source, "components": str(rule),
                     "mean F1 [95% t over folds]": f"{table.at['mean', 'f1']:.3f} [{lo:.3f}, {hi:.3f}]",
                     "mean AUC": table.at["mean", "auc"],
                     "per-fold mean F1": ", ".join(f"{v:.3f}" for v in folds[(source, rule)]),
                     "p vs first (paired over folds)": p})
    rows.append({"features": "chance (all positive)", "components": "-",
                 "mean F1 [95% t over folds]": f"{first.at['mean', 'f1_chance']:.3f}",
                 "mean AUC": 0.5})
    lines.append(f"| chance (all positive) | - | {first.at['mean', 'f1_chance']:.3f} | 0.500 | - | - |")
    per_au = pd.DataFrame({f"{s} [{r}]": t["f1"] for (s, r), t in tables.items()})
    per_au["chance"] = first["f1_chance"]
    per_au["test positives"] = first["n_test_pos"]
    lines += ["", "Per-AU F1 (mean over the folds where the AU has test positives):", "",
              markdown_table(per_au)]
    text = "\n".join(lines)
    (out / "au_baseline.md").write_text(text + "\n")
    write_result("au_baseline", {"mean over AUs": rows,
                                 "per-AU F1 (mean over the folds with test positives)":
                                 per_au.reset_index()},
                 command=command_line(__file__, argv), results_dir=args.results_dir,
                 meta={"protocol": protocol, "frames": "apex:2", "rows": len(labels),
                       "AUs": len(first) - 1, "corpus frames": args.frames, "seed": args.seed})
    print(text)


if __name__ == "__main__":
    main()
