"""``d3dfacs demo``: the main job on the built-in synthetic corpus."""
from __future__ import annotations

from ..demo import DEMO_FRAMES, FULL_FRAMES

NAME = "demo"
ORDER = 1
HELP = "Run the main job on a synthetic corpus: synth, ingest, the pipeline steps, a summary."
EXAMPLES = f"""
  d3dfacs demo                          # small preset, shrunk to {DEMO_FRAMES} frames per sequence
  d3dfacs demo --full --out d3dfacs-demo-full   # the full size: {FULL_FRAMES} frames per sequence
  d3dfacs demo --out /tmp/demo --preset tiny
  d3dfacs demo --frames 26 --out d3dfacs-demo-26   # another length per sequence

The default demo has every subject, sequence, AU, method, report section,
split and baseline of --full at the same UV map size; it shrinks only the
frames per sequence (the same motion, sampled more coarsely), so it takes
minutes on 2 cores. A rerun into a folder holding a corpus of another size
is refused (use another --out).
"""


def configure(parser) -> None:
    parser.add_argument("--out", default="d3dfacs-demo", help="output folder (default ./d3dfacs-demo)")
    parser.add_argument("--preset", default="small", help="synthetic preset (default small)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--full", action="store_true",
                        help=f"full size: {FULL_FRAMES} frames per sequence instead of "
                             f"{DEMO_FRAMES}")
    parser.add_argument("--frames", type=int, default=None,
                        help=f"frames per sequence (default {DEMO_FRAMES}, or {FULL_FRAMES} "
                             f"with --full)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: in process for small jobs, else 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..demo import run_demo
    overrides = {"n_frames": args.frames} if args.frames else {}
    result = run_demo(args.out, preset=args.preset, seed=args.seed, workers=args.workers,
                      progress=not args.quiet, full=args.full, **overrides)
    print("\n== summary")
    from ..store import Store
    from ..transforms.provenance import status
    store = Store.open(result.store_url)
    sequences = store.table("sequences")
    print(f"store: {result.store_url}")
    print(f"{sequences['subject'].nunique()} subjects, {len(sequences)} sequences, "
          f"{int(sequences['n_frames'].sum())} frames")
    print(result.size)
    table = status(store)
    print(table.pivot_table(index="step", columns="state", values="sequence_id",
                            aggfunc="count", fill_value=0).to_string())
    from ..splits.baseline import format_table
    from ..evaluation.report import HEADLINE_HEADERS
    evaluation = result.reports["evaluate"]
    print(f"\nevaluation report: {evaluation.report_path}")
    print(evaluation.headline.rename(columns=HEADLINE_HEADERS).to_string(
        index=False, float_format=lambda v: f"{v:.3f}"))
    from ..demo import DEMO_FEATURES
    print(f"\nAU recognition baseline (logistic regression per AU on {DEMO_FEATURES}, "
          f"{result.protocol} subject-exclusive splits in {result.splits_dir}):")
    print(format_table(result.reports["baseline"]))
    from ..demo import COMPARISON_FEATURES
    comparison = result.reports["comparison"].set_index("au").loc["mean"]
    print(f"the same splits on {COMPARISON_FEATURES}: mean F1 {comparison['f1']:.3f}, "
          f"AUC {comparison['auc']:.3f}")
    width = max(map(len, [*result.timings_s, "time per stage:"])) + 2
    print(f"\n{'time per stage:':<{width}} {'wall':>7}   {'CPU':>7}")
    for label, seconds in result.timings_s.items():
        print(f"  {label:<{width - 2}} {seconds:7.1f} s {result.cpu_s[label]:7.1f} s")
    print(f"  {'total':<{width - 2}} {sum(result.timings_s.values()):7.1f} s "
          f"{sum(result.cpu_s.values()):7.1f} s")
    return 0
