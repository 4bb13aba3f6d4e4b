"""``d3dfacs check``: an fsck for stores."""
from __future__ import annotations

from ._common import add_store_arguments, storage_options

NAME = "check"
ORDER = 85
HELP = "Check a store for damage (catalogue, tables, arrays); --repair quarantines it."
EXAMPLES = """
  d3dfacs check STORE                 # exit status 1 when anything is damaged
  d3dfacs check STORE --deep          # also decode every chunk (reads everything)
  d3dfacs check STORE --repair        # roll back damaged tables, quarantine damaged arrays
  d3dfacs check STORE --repair --plan # print what --repair would do; change nothing

exit status: 0 no damage; 1 damage found (with --repair: and repaired); 2 damage
left after --repair.
  d3dfacs check s3://bucket/d3dfacs --storage-option endpoint_url=http://127.0.0.1:9000
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("--deep", action="store_true",
                        help="decode every chunk of every catalogued array")
    parser.add_argument("--repair", action="store_true",
                        help="roll the catalogue back past damaged tables; move damaged array "
                             "prefixes to zarr/_quarantine/ and drop their catalogue rows")
    parser.add_argument("--plan", action="store_true",
                        help="with --repair: print the repair plan and change nothing")
    parser.add_argument("--lock-timeout", type=float, default=3600.0, metavar="SECONDS",
                        help="with --repair: wait this long for a running ingest/run (default 3600)")


def run(args) -> int:
    from ..store.check import check_store, repair_store
    options = storage_options(args)
    if args.repair:
        import sys

        def waiting(holder: str) -> None:
            print(f"d3dfacs check: another writer holds {args.store}/.run.lock ({holder}); "
                  f"waiting up to {args.lock_timeout:g} s", file=sys.stderr)

        report = repair_store(args.store, storage_options=options, deep=args.deep,
                              plan_only=args.plan, lock_timeout=args.lock_timeout,
                              on_lock_wait=waiting, progress=not args.quiet)
        print(report.summary())
        if args.plan:
            return 0 if report.ok else 1
        after = check_store(args.store, storage_options=options, deep=args.deep)
        print("after repair: " + ("OK" if after.ok else f"{len(after.problems)} problem(s) left"))
        for problem in after.problems:
            print(f"  {problem}")
        return 0 if report.ok else (1 if after.ok else 2)
    report = check_store(args.store, storage_options=options, deep=args.deep,
                         progress=not args.quiet)
    print(report.summary())
    return 0 if report.ok else 1
