"""``d3dfacs lineage``: the chain from a derived array back to the raw files."""
from __future__ import annotations

from ._common import add_store_arguments, open_store

NAME = "lineage"
ORDER = 42
HELP = "Print where a derived array came from, step by step, back to the raw files."
EXAMPLES = """
  d3dfacs lineage STORE sequences/Joe/1+2/rasterise/3f2a9c0d1e4b5a6f/image3d
  d3dfacs lineage STORE Joe/1+2 rasterise          # by sequence and step
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("array", metavar="ARRAY", help="a derived array path, or a sequence id")
    parser.add_argument("step", nargs="?", help="with a sequence id: the step")


def run(args) -> int:
    from ..materialise import lineage
    store = open_store(args)
    path = args.array
    if args.step:
        derived = store.table("derived")
        hit = derived[(derived["sequence_id"] == args.array) & (derived["step"] == args.step)]
        if hit.empty:
            from ..errors import D3dfacsError
            raise D3dfacsError(f"{args.array} has no {args.step!r} output")
        path = hit.iloc[0]["array_path"]
    for depth, entry in enumerate(lineage(store, path)):
        pad = "  " * depth
        if entry["step"] == "materialise":
            print(f"{pad}materialised from {entry['parent']} (catalogue v"
                  f"{entry['parent_catalog_version']}), stage {entry['stage']}, "
                  f"query {entry['query']}, at {entry['created_at']}")
        elif entry["step"] == "raw":
            state = "current" if entry.get("current") else "superseded by a re-ingest"
            print(f"{pad}raw  {entry['sequence_id']}  content {entry['fingerprint'][:16]} ({state})")
            for f in entry["files"]:
                names = "  ".join(str(v) for k, v in f.items() if k != "frame")
                print(f"{pad}  frame {f['frame']}: {names}")
        elif entry.get("missing"):
            print(f"{pad}{entry['step']}  fingerprint {entry['fingerprint'][:16]} (no longer catalogued)")
        else:
            print(f"{pad}{entry['step']}  {entry['array_path']}")
            print(f"{pad}  fingerprint {entry['fingerprint'][:16]}  params {entry['params']}  "
                  f"code {entry['code_version']}  at {entry['created_at']}")
    return 0
