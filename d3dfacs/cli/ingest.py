"""``d3dfacs ingest``: turn a D3DFACS-format RAW tree into a store."""
from __future__ import annotations

NAME = "ingest"
ORDER = 30
HELP = "Ingest a D3DFACS-format RAW tree (OBJ+BMP or FLAME PLY) into a store."
EXAMPLES = """
  d3dfacs synth RAW --preset tiny && d3dfacs ingest RAW STORE
  d3dfacs ingest RAW STORE --workers 4 --with-groundtruth
  d3dfacs ingest ALIGNMENTS STORE --format flame-ply     # the FLAME-registered release
  d3dfacs ingest RAW STORE --pattern '(?P<combo>.+)-f(?P<frame>\\d+)\\.(?P<ext>obj|bmp)'
  d3dfacs ingest RAW s3://bucket/d3dfacs --storage-option endpoint_url=http://127.0.0.1:9000
Rerunning is cheap: sequences whose files are unchanged are skipped, and a
killed run resumes where its last catalogue commit left off. Two ingests (or
an ingest and a run) on one store take turns on STORE/.run.lock. Exit status
is 0 when every sequence was ingested, 3 when some were quarantined.
"""


def configure(parser) -> None:
    from ._common import add_store_arguments
    parser.add_argument("raw", metavar="RAW", help="the RAW corpus folder")
    add_store_arguments(parser)
    parser.add_argument("--format", choices=("obj", "flame-ply"), default="obj",
                        help="obj: OBJ meshes + BMP textures (default); flame-ply: "
                             "FLAME-topology PLY meshes in metres")
    parser.add_argument("--with-groundtruth", action="store_true",
                        help="also store RAW/groundtruth/*.npz arrays (synthetic corpora)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes, one sequence per task (default: in process "
                             "for a small corpus, else 2; 1 = in process)")
    parser.add_argument("--pattern", metavar="REGEX", default=None,
                        help="file-name regex with a (?P<frame>...) group and optionally "
                             "(?P<ext>...); default '<folder>_<NNN>.<ext>'")
    parser.add_argument("--batch-size", type=int, default=8, metavar="N",
                        help="commit the catalogue every N finished sequences (default 8)")
    parser.add_argument("--lock-timeout", type=float, default=3600.0, metavar="SECONDS",
                        help="wait this long for another writer on the same store (default 3600)")
    parser.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true",
                        help="no progress bar")


def run(args) -> int:
    import sys
    from ..ingest.ingest_raw import ingest
    from ._common import storage_options

    def waiting(holder: str) -> None:
        print(f"d3dfacs ingest: another writer holds {args.store}/.run.lock ({holder}); "
              f"waiting up to {args.lock_timeout:g} s", file=sys.stderr)

    report = ingest(args.raw, args.store, format=args.format,
                    with_groundtruth=args.with_groundtruth, workers=args.workers,
                    progress=not args.quiet, name_pattern=args.pattern,
                    storage_options=storage_options(args), batch_size=args.batch_size,
                    lock_timeout=args.lock_timeout, on_lock_wait=waiting)
    print(report.summary())
    return 3 if report.quarantined else 0
