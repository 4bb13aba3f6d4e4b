"""``d3dfacs resynthesise``: a sequence back from its model parameters (eq. 3)."""
from __future__ import annotations

from ._common import add_overwrite_argument, add_store_arguments, open_store, print_table

NAME = "resynthesise"
ORDER = 51
HELP = ("Re-synthesise a sequence from its parameter trajectory b_X(t) and write its meshes; "
        "report storage ratio and error against the number of components.")
EXAMPLES = """
  d3dfacs resynthesise STORE default Joe/12 --out joe12/
  d3dfacs resynthesise STORE default Joe/12 --out joe12/ --components 10 --format ply
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("model", help="model name")
    parser.add_argument("sequence", help="sequence id, e.g. Joe/12")
    parser.add_argument("--out", required=True,
                        help="output folder (new or empty; written all-or-nothing)")
    add_overwrite_argument(parser)
    parser.add_argument("--components", type=int, default=None, help="use the first K components")
    parser.add_argument("--format", choices=["obj", "ply"], default="obj")


def run(args) -> int:
    from ..model.api import resynthesise_sequence
    store = open_store(args)
    written, report = resynthesise_sequence(store, args.model, args.sequence, args.out,
                                            n_components=args.components, fmt=args.format,
                                            overwrite=args.overwrite)
    print(f"wrote {len(written)} meshes to {args.out}")
    print_table(report)
    return 0
