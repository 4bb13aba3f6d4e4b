"""``d3dfacs baseline``: per-AU logistic regression on a splits folder."""
from __future__ import annotations

from ._common import add_overwrite_argument

NAME = "baseline"
ORDER = 61
HELP = ("Train one logistic regression per AU on each fold of a 'd3dfacs splits' folder and "
        "report per-AU F1 and AUC (writes baseline.csv and baseline_f1.png).")
EXAMPLES = """
  d3dfacs baseline splits/k5
  d3dfacs baseline splits/loso --fold 0 --fold 1 --C 0.1
  d3dfacs baseline splits/k3 --components all    # no PCA: every dimension standardised
"""


def configure(parser) -> None:
    parser.add_argument("directory", metavar="DIR", help="folder written by d3dfacs splits")
    parser.add_argument("--fold", type=int, action="append", help="only this fold (repeatable)")
    parser.add_argument("--C", type=float, default=1.0, help="inverse regularisation strength")
    parser.add_argument("--max-iter", type=int, default=1000)
    parser.add_argument("--components", default="cv",
                        help="training-fold PCA size: cv (chosen by subject-disjoint inner "
                             "cross-validation on the training folds, default), all (no PCA) "
                             "or an integer")
    add_overwrite_argument(parser, "DIR (its baseline files)")


def run(args) -> int:
    from ..splits.baseline import format_table, run_baseline
    summary = run_baseline(args.directory, folds=args.fold, C=args.C, max_iter=args.max_iter,
                           components=args.components, overwrite=args.overwrite,
                           progress=not args.quiet)
    print(format_table(summary))
    print(f"wrote {args.directory}/baseline.csv, baseline_folds.csv, baseline_f1.png")
    return 0
