"""``d3dfacs splits``: subject-exclusive AU-recognition splits, labels and features."""
from __future__ import annotations

from ._common import add_overwrite_argument, add_store_arguments, open_store

NAME = "splits"
ORDER = 60
HELP = ("Write subject-exclusive train/test splits (loso, kfold:K, holdout:F or your own "
        "folds), per-frame AU labels and features for AU recognition.")
EXAMPLES = """
  d3dfacs splits STORE --protocol loso --out splits/loso
  d3dfacs splits STORE --protocol kfold:5 --aus 1,2,4,12 --frames apex:3 \\
      --features groundtruth-landmarks@neutral --out splits/k5
  d3dfacs splits STORE --fixed bp4d_folds.csv --frames all --features model:default --out splits/fixed
  d3dfacs splits STORE --protocol holdout:0.3 --seed 1 --min-count 10 --out splits/h30
  then:  d3dfacs baseline splits/k5
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--protocol", default="loso",
                       help="loso (default), kfold:K or holdout:FRACTION")
    group.add_argument("--fixed", metavar="FILE",
                       help="your own folds: a CSV with columns subject,fold (-1 = always train)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="folder to write (new or empty; written all-or-nothing)")
    add_overwrite_argument(parser)
    labels = parser.add_mutually_exclusive_group()
    labels.add_argument("--aus", metavar="LIST", help="label codes, e.g. 1,2,4,12")
    labels.add_argument("--min-count", type=int, default=None, metavar="N",
                        help="label every code coded in at least N sequences (default 5)")
    parser.add_argument("--include-ad", action="store_true",
                        help="admit Action Descriptors (kinds AD, behaviour) as labels")
    parser.add_argument("--include-eye-head", action="store_true",
                        help="admit eye and head codes as labels")
    parser.add_argument("--frames", default="peak",
                        help="peak (default), apex:K (peak +/- K frames) or all (all:K)")
    parser.add_argument("--features", metavar="SOURCE",
                        help="landmarks:<step>, model:<name>, meshes:<step>, textures or "
                             "groundtruth-landmarks; add @neutral for change from the "
                             "sequence's first frame")
    parser.add_argument("--seed", type=int, default=0, help="holdout subject order")


def run(args) -> int:
    from ..splits.make import DEFAULT_MIN_COUNT, make_splits
    result = make_splits(
        open_store(args), args.protocol, fixed=args.fixed, out=args.out, aus=args.aus,
        min_count=DEFAULT_MIN_COUNT if args.min_count is None else args.min_count,
        include_ad=args.include_ad, include_eye_head=args.include_eye_head,
        frames=args.frames, features=args.features, seed=args.seed,
        overwrite=args.overwrite, progress=not args.quiet)
    tested = result.splits[result.splits["split"] == "test"]
    print(f"{len(result.labels)} rows, {len(result.codes)} labels "
          f"({', '.join(f'AU{c}' for c in result.codes)}), {len(result.folds)} folds "
          f"-> {result.out}")
    table = result.au_counts.copy()
    table.insert(0, "test subjects", [", ".join(tested.loc[tested["fold"] == f, "subject"])
                                      for f in table.index])
    print(table.to_string())
    if result.skipped:
        print(f"skipped {len(result.skipped)} sequences without a known peak frame")
    return 0
