"""``d3dfacs query``: sequences (or frames) by AU combination, subject and intensity."""
from __future__ import annotations

NAME = "query"
ORDER = 32
HELP = "Find sequences or frames by AU combination, subject, expert status and intensity."
EXAMPLES = """
  d3dfacs query STORE "1+2"                      # sequences with AU1 and AU2 (and maybe more)
  d3dfacs query STORE "1+2" --exact              # exactly AU1+AU2
  d3dfacs query STORE "12+15" --any --none "25"  # AU12 or AU15, without AU25
  d3dfacs query STORE "12" --min-intensity C --laterality L
  d3dfacs query STORE --subject Joe --expert --format csv
  d3dfacs query STORE "25+26" --frames --peak-window 3 --format json
"""

COLUMNS = ["sequence_id", "subject", "combo", "n_frames", "first_frame", "last_frame",
           "peak_frame", "source"]
FRAME_COLUMNS = ["sequence_id", "frame", "frame_index", "is_peak", "obj_path", "bmp_path"]


def configure(parser) -> None:
    from ._common import add_store_arguments
    add_store_arguments(parser)
    parser.add_argument("codes", nargs="?", default=None, metavar="FACS",
                        help="AU combination such as '1+2' (all of them, by default)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--any", action="store_true", help="at least one of the codes")
    mode.add_argument("--exact", action="store_true", help="exactly these codes")
    parser.add_argument("--none", metavar="FACS", default=None,
                        help="and none of these codes")
    parser.add_argument("--subject", action="append", default=None, metavar="NAME",
                        help="only this subject (repeatable)")
    expert = parser.add_mutually_exclusive_group()
    expert.add_argument("--expert", dest="expert", action="store_const", const=True,
                        default=None, help="FACS experts' sequences only")
    expert.add_argument("--non-expert", dest="expert", action="store_const", const=False,
                        help="non-experts' sequences only")
    parser.add_argument("--min-intensity", metavar="A-E", default=None,
                        help="the asked codes coded at this intensity or higher")
    parser.add_argument("--laterality", metavar="L|R|U|...", default=None,
                        help="a code of this laterality among the asked ones")
    parser.add_argument("--min-frames", type=int, default=None)
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--frames", action="store_true", help="list frames, not sequences")
    parser.add_argument("--peak-window", type=int, default=None, metavar="K",
                        help="with --frames: only the peak frame +- K")
    parser.add_argument("--format", choices=("table", "csv", "json"), default="table")


def filters(args) -> dict:
    """The Store.sequences keywords of the parsed arguments."""
    key = "exactly" if args.exact else "any_of" if args.any else "all_of"
    return {key: args.codes, "none_of": args.none, "subject": args.subject,
            "expert": args.expert, "min_intensity": args.min_intensity,
            "laterality": args.laterality, "min_frames": args.min_frames,
            "max_frames": args.max_frames}


def run(args) -> int:
    from ..errors import ParameterError
    from ._common import open_store, print_table
    store = open_store(args)
    if args.peak_window is not None and not args.frames:
        raise ParameterError("--peak-window needs --frames")
    if args.frames:
        result = store.frames(**filters(args), peak_window=args.peak_window)[FRAME_COLUMNS]
    else:
        result = store.sequences(**filters(args))[COLUMNS]
    print_table(result, args.format)
    return 0
