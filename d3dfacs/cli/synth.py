"""``d3dfacs synth``: write a synthetic corpus in the D3DFACS layout."""
from __future__ import annotations

from ._common import add_overwrite_argument

NAME = "synth"
ORDER = 20
HELP = "Write a synthetic D3DFACS-format corpus (OBJ+BMP or FLAME PLY) with ground truth."
EXAMPLES = """
  d3dfacs synth /tmp/tiny --preset tiny                 # 2 subjects, seconds
  d3dfacs synth /tmp/demo --preset small --seed 1       # the demo corpus
  d3dfacs synth /tmp/t2 --preset table2 --resolution 512x640 --frames 30
  d3dfacs synth /tmp/paper --preset paper --subjects Joe,Eva --max-sequences 5
  d3dfacs synth /tmp/flame --preset small --format flame-ply
  d3dfacs synth /tmp/t2p --preset table2 --difficulty paper   # as hard as real captures
  d3dfacs synth /tmp/pose --preset small --session-pose-deg 10 # sessions 10 deg apart
"""


def _resolution(text: str) -> tuple[int, int]:
    import argparse
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROWSxCOLS such as 128x160, not {text!r}")
    return rows, cols


def configure(parser) -> None:
    parser.add_argument("out", metavar="OUT",
                        help="corpus root: new or empty (created if missing), written "
                             "all-or-nothing")
    add_overwrite_argument(parser, "OUT (a corpus d3dfacs synth wrote)")
    parser.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper", "table2"],
                        help="corpus recipe (default tiny)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--frames", type=int, metavar="N", help="frames per sequence")
    parser.add_argument("--vertices", type=int, metavar="N", help="approximate vertices per mesh")
    parser.add_argument("--resolution", type=_resolution, metavar="ROWSxCOLS",
                        help="UV map size, e.g. 128x160")
    who = parser.add_mutually_exclusive_group()
    who.add_argument("--subjects", metavar="A,B", help="comma-separated subject names")
    who.add_argument("--n-subjects", type=int, metavar="N", help="the first N subjects")
    parser.add_argument("--max-sequences", type=int, metavar="N",
                        help="at most N sequences per subject")
    # no argparse choices: a bad value is the generator's one-line error naming them
    parser.add_argument("--difficulty", default="easy", metavar="{easy,paper,hard}",
                        help="physical mechanisms of real captures: easy (default, fast "
                             "unit-test corpus), paper (calibrated to D3DFACS) or hard")
    parser.add_argument("--session-pose-deg", type=float, default=None, metavar="DEG",
                        help="turn each of a subject's sequences after its first by exactly "
                             "DEG degrees (about the neck, mostly yaw) against the first; "
                             "default: each sequence's own random pose")
    parser.add_argument("--format", default="obj", choices=["obj", "flame-ply"],
                        help="raw OBJ+BMP (default) or the FLAME-registered PLY layout")
    parser.add_argument("--no-groundtruth", action="store_true",
                        help="do not write groundtruth/")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes writing sequences in parallel (default: in process "
                             "for a small corpus, else 2; same files)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from ..synth import generate_corpus
    subjects = args.n_subjects if args.n_subjects is not None else (
        [s for s in args.subjects.split(",") if s.strip()] if args.subjects else None)
    manifest = generate_corpus(
        args.out, preset=args.preset, seed=args.seed, subjects=subjects,
        sequences=args.max_sequences, n_frames=args.frames, n_vertices=args.vertices,
        resolution=args.resolution, progress=not args.quiet,
        with_groundtruth=not args.no_groundtruth, format=args.format, workers=args.workers,
        difficulty=args.difficulty, session_pose_deg=args.session_pose_deg,
        overwrite=args.overwrite)
    print(f"wrote {manifest.root} ({args.preset}, seed {args.seed}, {args.format}, "
          f"difficulty {args.difficulty})")
    print(manifest.summary().to_string(index=False))
    return 0
