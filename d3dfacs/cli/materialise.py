"""``d3dfacs materialise``: a registered subset as a self-contained store or plain files."""
from __future__ import annotations

from ..names import STEP2_METHODS

from ._common import add_overwrite_argument, add_store_arguments, open_store

NAME = "materialise"
ORDER = 45
HELP = ("Write the sequences a query selects, at one pipeline stage, as a new store "
        "or as npz/obj/ply files with a manifest.")
EXAMPLES = """
  d3dfacs materialise STORE --where 12+25 --stage rasterised --out au12_25
  d3dfacs materialise STORE --where 12 --subject Joe --stage registered:aam_tps --out joe12.store
  d3dfacs materialise STORE --any 1+2 --none 4 --stage meshes:aam_tps --format obj --out brows_obj
  d3dfacs materialise STORE --where 25 --stage meshes:lk --format npz --out lips --compute --serial
  d3dfacs lineage au12_25 Joe/12+25 rasterise          # the chain, back through the parent
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("--where", default=None, metavar="FACS",
                        help="sequences coded with all of these codes, e.g. '12+25'")
    parser.add_argument("--any", dest="any_of", default=None, metavar="FACS",
                        help="... and with at least one of these")
    parser.add_argument("--none", dest="none_of", default=None, metavar="FACS",
                        help="... and with none of these")
    parser.add_argument("--subject", action="append", default=None,
                        help="only this subject's sequences (repeatable)")
    parser.add_argument("--stage", required=True,
                        help="raw, rasterised, registered:<method> or meshes:<method> "
                             f"(methods: {', '.join(STEP2_METHODS)})")
    parser.add_argument("--out", required=True, metavar="OUT",
                        help="a local folder that does not exist yet")
    parser.add_argument("--format", default="store", choices=("store", "npz", "obj", "ply", "glb"),
                        help="a d3dfacs store (default), one .npz per sequence, or one "
                             "mesh file per frame (raw and meshes:* stages)")
    parser.add_argument("--compute", action="store_true",
                        help="run the transforms the stage needs that have not run")
    add_overwrite_argument(parser, "OUT")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, default=2,
                       help="with --compute: local worker processes (default 2)")
    group.add_argument("--serial", action="store_true", help="with --compute: in this process")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from ..materialise.subset import materialise
    store = open_store(args, mode="r+" if args.compute else "r")
    subject = args.subject[0] if args.subject and len(args.subject) == 1 else args.subject
    report = materialise(
        store, where=args.where, any_of=args.any_of, none_of=args.none_of, subject=subject,
        stage=args.stage, out=args.out, format=args.format, compute=args.compute,
        overwrite=args.overwrite, executor="serial" if args.serial else "process",
        workers=args.workers, progress=not args.quiet)
    for line in report.computed:
        print(f"computed first: {line}")
    print(report.summary_line())
    print(f"  sequences: {', '.join(report.sequences)}")
    print(f"  steps: {', '.join(report.steps)}")
    print(f"  {report.parent_line()}")
    if report.format != "store":
        print(f"  manifest: {report.out}/manifest.csv ({report.files} rows)")
    return 0
