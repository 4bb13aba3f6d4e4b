"""Step-2 methods per Table-2 row over corpus seeds: landmark and dense error, time.

Synthesises the ``table2`` preset at ``--difficulty`` (default ``paper``) for
each seed, ingests it, runs every Step-2 method and :func:`d3dfacs.evaluate`,
and prints, per Table-2 row and method, the landmark error (px@1024, mean
over the non-annotated frames) and the dense correspondence error (mm,
pooled over the non-neutral frames), each as the mean over seeds with its
95% Student-t confidence interval, plus paired t-tests of ``aam_dense``
against every other method, and the time per frame of each method.

    nice -n 10 .venv/bin/python benchmarks/bench_registration_methods.py \\
        --seeds 0,1,2 --rows 256 --frames 24 --out bench-methods

Reduced frames / resolution keep it within the 2-core machine's budget; the
figures in ``docs/registration.md`` say which were used.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from d3dfacs.evaluation import evaluate
from d3dfacs.evaluation.seeds import mean_ci, paired_p
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.synth import generate_corpus
from d3dfacs.transforms import run

from _results import add_result_arguments, command_line, result_name, write_result


METHODS = ("lk", "lk_tps", "aam_tps", "aam_flow", "aam_dense")


def one_seed(root: Path, seed: int, args) -> tuple[pd.DataFrame, dict]:
    raw, url = root / f"seed{seed}" / "raw", root / f"seed{seed}" / "store"
    if not (raw / "facs_coding.csv").exists():
        generate_corpus(raw, preset="table2", seed=seed, n_frames=args.frames,
                        resolution=(args.rows, args.rows * 5 // 4), n_vertices=args.vertices,
                        difficulty=args.difficulty, progress=False)
    if not Path(url).exists():
        ingest(raw, url, with_groundtruth=True, progress=False)
    store = Store.open(url, mode="r+")
    run(store, "rasterise", progress=False)
    seconds = {}
    for method in METHODS:
        report = run(store, method, progress=False)
        if report.computed:
            seconds[method] = report.seconds / max(report.frames, 1)
    result = evaluate(store.refresh(), methods=METHODS, out=root / f"seed{seed}" / "report",
                      frame_step=args.frame_step, overwrite=True)
    t2 = result.tables["table2"][["combo", "sequence_id"]]
    landmarks = result.tables["table2"].melt(
        id_vars=["combo", "sequence_id"], value_vars=[f"{m}_px_1024" for m in METHODS],
        var_name="method", value_name="landmark_px_1024")
    landmarks["method"] = landmarks["method"].str.replace("_px_1024", "", regex=False)
    dense = result.tables["dense_per_sequence"][["sequence_id", "method", "mean_mm"]]
    rows = landmarks.merge(dense, on=["sequence_id", "method"], how="left").merge(t2)
    return rows.assign(seed=seed), seconds


def paper_size_timing(root: Path, rows: int, frames: int, repeats: int = 2) -> pd.DataFrame:
    """Seconds per frame of aam_tps and aam_dense (the transforms, writing included)
    on one paper-difficulty sequence at ``rows`` x 5/4 rows, best of ``repeats``."""
    raw, url = root / "timing" / "raw", root / "timing" / "store"
    if not (raw / "facs_coding.csv").exists():
        generate_corpus(raw, preset="table2", seed=0, subjects=1, sequences=["12+10"],
                        n_frames=frames, resolution=(rows, rows * 5 // 4),
                        difficulty="paper", progress=False)
    if not Path(url).exists():
        ingest(raw, url, with_groundtruth=True, progress=False)
    store = Store.open(url, mode="r+")
    run(store, "rasterise", progress=False)
    best = {}
    for attempt in range(repeats):
        for method in ("aam_tps", "aam_dense"):   # interleaved: same machine load
            report = run(store, method, params={"max_nfev": 40 + attempt}, progress=False)
            best[method] = min(best.get(method, np.inf), report.seconds / max(report.frames, 1))
    return pd.DataFrame([{"method": m, "s_per_frame": s, "ratio_to_aam_tps":
                          s / best["aam_tps"]} for m, s in best.items()])


def summarise(values: pd.DataFrame) -> pd.DataFrame:
    out = []
    for (combo, method), part in values.groupby(["combo", "method"], sort=False):
        row = {"combo": combo, "method": method}
        for measure in ("landmark_px_1024", "mean_mm"):
            row[measure], row[f"{measure}_lo"], row[f"{measure}_hi"] = mean_ci(part[measure])
            rival = values[(values["combo"] == combo) & (values["method"] == "aam_dense")]
            mine = rival.sort_values("seed")[measure].values
            theirs = part.sort_values("seed")[measure].values
            row[f"{measure}_p_vs_aam_dense"] = (np.nan if method == "aam_dense"
                                                else paired_p(mine, theirs))
        out.append(row)
    return pd.DataFrame(out)


def markdown(summary: pd.DataFrame) -> str:
    def cell(r, m, digits):
        return f"{r[m]:.{digits}f} [{r[m + '_lo']:.{digits}f}, {r[m + '_hi']:.{digits}f}]"
    lines = ["| Table-2 row | method | landmark px@1024 | dense mm | p landmark vs aam_dense "
             "| p dense vs aam_dense |", "|---|---|---|---|---|---|"]
    for r in summary.to_dict("records"):
        p = [("-" if not np.isfinite(r[f"{m}_p_vs_aam_dense"]) else f"{r[f'{m}_p_vs_aam_dense']:.3f}")
             for m in ("landmark_px_1024", "mean_mm")]
        lines.append(f"| {r['combo']} | {r['method']} | {cell(r, 'landmark_px_1024', 2)} | "
                     f"{cell(r, 'mean_mm', 2)} | {p[0]} | {p[1]} |")
    return "\n".join(lines)


def wide_markdown(summary: pd.DataFrame) -> str:
    """One line per Table-2 row: every method's landmark and dense mean [95% CI],
    and whether aam_dense is lowest on both (with the largest paired-t p-value
    against the runner-up on each measure)."""
    methods = list(dict.fromkeys(summary["method"]))
    head = ["Table-2 row"] + [f"{m} lm px@1024 / dense mm" for m in methods] + [
        "aam_dense best on both? (max p vs others: lm, dense)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for combo, part in summary.groupby("combo", sort=False):
        part = part.set_index("method")
        cells = [combo]
        for m in methods:
            r = part.loc[m]
            cells.append(f"{r.landmark_px_1024:.2f} [{r.landmark_px_1024_lo:.2f}, "
                         f"{r.landmark_px_1024_hi:.2f}] / {r.mean_mm:.2f} "
                         f"[{r.mean_mm_lo:.2f}, {r.mean_mm_hi:.2f}]")
        best = all(part[measure].idxmin() == "aam_dense"
                   for measure in ("landmark_px_1024", "mean_mm"))
        others = part.drop("aam_dense")
        p = [others[f"{measure}_p_vs_aam_dense"].max() for measure in ("landmark_px_1024", "mean_mm")]
        cells.append(f"{'yes' if best else 'NO'} ({p[0]:.3f}, {p[1]:.3f})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _timing_lines(timing: pd.DataFrame, args) -> list:
    return ["", f"## Paper-size time per frame ({args.timing_rows}x{args.timing_rows * 5 // 4}, "
            f"{args.timing_frames} frames, transforms incl. writing, best of 2, interleaved)",
            ""] + [f"- {r.method}: {r.s_per_frame:.3f} s/frame ({r.ratio_to_aam_tps:.2f}x aam_tps)"
                   for r in timing.itertuples()]


def report(root: Path, args, values: pd.DataFrame, times) -> str:
    summary = summarise(values)
    summary.to_csv(root / "summary.csv", index=False)
    overall = values.groupby(["seed", "method"])[["landmark_px_1024", "mean_mm"]].mean()
    text = [f"# Step-2 methods, table2 preset, difficulty {args.difficulty}, "
            f"{args.rows}x{args.rows * 5 // 4}, {args.frames} frames, seeds {args.seeds}",
            "", wide_markdown(summary), "", markdown(summary), "",
            "## Mean over rows (per seed, then over seeds)", ""]
    for method, part in overall.groupby(level="method"):
        lm, dn = mean_ci(part["landmark_px_1024"]), mean_ci(part["mean_mm"])
        text.append(f"- {method}: landmark {lm[0]:.2f} [{lm[1]:.2f}, {lm[2]:.2f}] px@1024, "
                    f"dense {dn[0]:.3f} [{dn[1]:.3f}, {dn[2]:.3f}] mm")
    if times is not None and len(times):
        per_frame = times.groupby("method")["s_per_frame"].mean()
        text += ["", "## Time per frame (s, this machine, incl. writing)", ""]
        text += [f"- {m}: {s:.3f}" for m, s in per_frame.items()]
    return text


def write_results(args, values: pd.DataFrame, times, timing, argv) -> None:
    """``registration_methods``: per row and method the mean [95% CI] over seeds
    with aam_dense's paired p-values, the mean over rows, and the times."""
    summary = summarise(values)
    overall = values.groupby(["seed", "method"])[["landmark_px_1024", "mean_mm"]].mean()
    means = []
    for method, part in overall.groupby(level="method"):
        lm, dn = mean_ci(part["landmark_px_1024"]), mean_ci(part["mean_mm"])
        means.append({"method": method, "landmark px@1024": lm[0], "landmark CI low": lm[1],
                      "landmark CI high": lm[2], "dense mm": dn[0], "dense CI low": dn[1],
                      "dense CI high": dn[2]})
    tables = {"per Table-2 row, mean over seeds [95% t interval]": summary,
              "mean over rows (per seed, then over seeds)": means}
    if times is not None and len(times):
        tables["time per frame (s, this machine, incl. writing)"] = (
            times.groupby("method", as_index=False)["s_per_frame"].mean())
    if timing is not None:
        tables["paper-size time per frame"] = timing
    write_result(result_name("registration_methods", args.quick), tables,
                 command=command_line(__file__, argv), results_dir=args.results_dir,
                 meta={"preset": "table2", "difficulty": args.difficulty, "seeds": args.seeds,
                       "UV map": f"{args.rows}x{args.rows * 5 // 4}", "frames": args.frames,
                       "vertices": args.vertices, "frame step": args.frame_step})


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--rows", type=int, default=256, help="UV map rows (cols = 5/4 rows)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--vertices", type=int, default=8000)
    parser.add_argument("--frame-step", type=int, default=2)
    parser.add_argument("--difficulty", default="paper")
    parser.add_argument("--out", default="bench-methods")
    parser.add_argument("--timing-rows", type=int, default=1024,
                        help="also time aam_tps vs aam_dense at this size (0: skip)")
    parser.add_argument("--timing-frames", type=int, default=8)
    parser.add_argument("--report-only", action="store_true",
                        help="rebuild summary.md from OUT's per_seed.csv and timing CSVs")
    parser.add_argument("--quick", action="store_true",
                        help="seeds 0,1, 128 rows, 12 frames, 2000 vertices, no paper-size timing")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.rows, args.frames, args.vertices, args.timing_rows = "0,1", 128, 12, 2000, 0
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        values = pd.read_csv(root / "per_seed.csv")
        times = pd.read_csv(root / "times.csv") if (root / "times.csv").exists() else None
        text = report(root, args, values, times)
        if (root / "timing.csv").exists():
            text += _timing_lines(pd.read_csv(root / "timing.csv"), args)
        (root / "summary.md").write_text("\n".join(text) + "\n")
        print("\n".join(text))
        timing = pd.read_csv(root / "timing.csv") if (root / "timing.csv").exists() else None
        write_results(args, values, times, timing, argv)
        return
    per_seed, times = [], []
    for seed in [int(s) for s in args.seeds.split(",")]:
        values, seconds = one_seed(root, seed, args)
        per_seed.append(values)
        times.append(pd.DataFrame([{"seed": seed, "method": m, "s_per_frame": s}
                                   for m, s in seconds.items()]))
        print(f"seed {seed} done", flush=True)
    values = pd.concat(per_seed, ignore_index=True)
    values.to_csv(root / "per_seed.csv", index=False)
    times = pd.concat(times, ignore_index=True)
    times.to_csv(root / "times.csv", index=False)
    text = report(root, args, values, times)
    timing = None
    if args.timing_rows:
        timing = paper_size_timing(root, args.timing_rows, args.timing_frames)
        timing.to_csv(root / "timing.csv", index=False)
        text += _timing_lines(timing, args)
    (root / "summary.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    write_results(args, values, times, timing, argv)


if __name__ == "__main__":
    main()
