"""``d3dfacs evaluate``: the paper's experiments, quantitatively, as a report."""
from __future__ import annotations

from ._common import add_overwrite_argument, add_store_arguments, open_store

NAME = "evaluate"
ORDER = 45
HELP = ("Evaluate the registrations against ground truth: Table 2 beside the paper's, "
        "Figures 3-4, dense correspondence error, model quality; writes a report folder.")
EXAMPLES = """
  d3dfacs evaluate STORE --out report/                      # every method, every sequence
  d3dfacs evaluate STORE --methods lk,aam_tps --out report/
  d3dfacs evaluate STORE --where 25 --out report/           # sequences coded with AU25
  d3dfacs evaluate STORE --compute --model default --out report/   # run missing steps first
  d3dfacs evaluate STORE --frame-step 4 --out report/       # dense error on every 4th frame
  d3dfacs evaluate S0 --seed-store S1 --seed-store S2 --out report/   # 3 corpus seeds: CIs
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("--out", required=True, metavar="REPORT_DIR",
                        help="report folder (report.md, CSV, Parquet, PNG); new or empty, "
                             "written all-or-nothing")
    add_overwrite_argument(parser)
    # None: evaluate() takes every method of evaluation.sources.METHODS (not imported
    # here, so building the parser stays fast).
    parser.add_argument("--methods", default=None,
                        help="comma-separated Step-2 methods (default all four)")
    parser.add_argument("--where", default=None, metavar="FACS",
                        help="only sequences coded with all of these codes, e.g. '12+25'")
    parser.add_argument("--model", default=None, metavar="NAME",
                        help="morphable model to evaluate (default: 'default' if built)")
    parser.add_argument("--compute", action="store_true",
                        help="run missing pipeline steps first (otherwise they are reported)")
    parser.add_argument("--frame-step", type=int, default=1, metavar="N",
                        help="dense error on every N-th frame (default 1: all)")
    parser.add_argument("--figure4", type=int, default=4, metavar="N",
                        help="Figure-4 panels for at most N sequences (default 4)")
    parser.add_argument("--samples", type=int, default=100,
                        help="specificity samples per component count (default 100)")
    parser.add_argument("--workers", type=int, default=2,
                        help="with --compute: local worker processes (default 2; 1 = serial)")
    parser.add_argument("--seed-store", action="append", default=[], metavar="STORE",
                        help="another store of the same preset under another corpus seed "
                             "(repeatable): the report gives mean and 95%% CI over seeds "
                             "and which orderings are significant")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..evaluation import evaluate
    from ..evaluation.report import HEADLINE_HEADERS

    store = open_store(args, mode="r+" if args.compute else "r")
    options = dict(methods=args.methods, where=args.where, model=args.model,
                   compute=args.compute, frame_step=args.frame_step,
                   figure4_sequences=args.figure4, n_samples=args.samples,
                   executor="serial" if args.workers <= 1 else "process",
                   workers=max(1, args.workers), overwrite=args.overwrite,
                   progress=not args.quiet)
    if args.seed_store:
        return _run_seeds(args, store, options)
    result = evaluate(store, out=args.out, **options)
    head = result.headline.rename(columns=HEADLINE_HEADERS)
    timings = ", ".join(f"{k} {v:.1f} s" for k, v in result.timings_s.items())
    print(f"report: {result.report_path}  ({timings})")
    print(head.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"best Step-2 method: {result.best[1]}")
    if len(result.missing):
        counts = result.missing.groupby("step")["sequence_id"].count()
        print("missing (not evaluated; use --compute): "
              + ", ".join(f"{step} x{n}" for step, n in counts.items()))
    return 0


def _run_seeds(args, store, options) -> int:
    from ..evaluation.evaluate import evaluate_seeds
    from ..store import Store
    from ._common import storage_options
    others = [Store.open(url, mode="r+" if args.compute else "r",
                         storage_options=storage_options(args)) for url in args.seed_store]
    result = evaluate_seeds([store] + others, out=args.out, **options)
    head = result.tables["headline_seeds"]
    print(f"report: {result.report_path}  ({len(others) + 1} corpus seeds; mean [95% CI])")
    for row in head[head["measure"] == "landmark_error_px_1024"].itertuples(index=False):
        print(f"  {row.method:18s} landmark error {row.mean:8.2f} px@1024 "
              f"[{row.ci_low:.2f}, {row.ci_high:.2f}]")
    return 0
