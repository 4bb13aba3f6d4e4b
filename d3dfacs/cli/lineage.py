"""``d3dfacs lineage``: the chain from a derived array back to the raw files."""
from __future__ import annotations

from ._common import add_store_arguments, open_store

NAME = "lineage"
ORDER = 42
HELP = "Print where a derived array came from, step by step, back to the raw files."
EXAMPLES = """
  d3dfacs lineage STORE sequences/Joe/1+2/rasterise/3f2a9c0d1e4b5a6f/image3d
  d3dfacs lineage STORE Joe/1+2 rasterise          # by sequence and step
  d3dfacs lineage STORE Joe/1+2 sample_meshes      # a step as 'run' names it
  d3dfacs lineage STORE Joe/1+2 global:aam_tps     # or as a stage
"""


def configure(parser) -> None:
    add_store_arguments(parser)
    parser.add_argument("array", metavar="ARRAY", help="a derived array path, or a sequence id")
    parser.add_argument("step", nargs="?", help="with a sequence id: the step")


def resolve_step(sequence_id: str, name: str, steps: set[str]) -> str:
    """The catalogued step ``name`` means: itself, a stage name (``global:lk``)
    or the transform that wrote it (``register_global``, as ``run`` and
    ``status`` spell it), when that names exactly one output."""
    from ..names import step_of
    from ..errors import D3dfacsError
    from ..transforms import available, get_transform
    if name in steps or step_of(name) in steps:
        return name if name in steps else step_of(name)
    if name in available():
        prefix = get_transform(name).extra.get("step_prefix")
        found = sorted(s for s in steps if s == name or (prefix and s.startswith(prefix)))
        if len(found) == 1:
            return found[0]
        if found:
            raise D3dfacsError(f"{sequence_id}: {name} wrote several outputs here "
                               f"({', '.join(found)}); name one of them")
    raise D3dfacsError(f"{sequence_id} has no {name!r} output; it has "
                       f"{', '.join(sorted(steps)) or 'none'}")


def run(args) -> int:
    from ..materialise.subset import lineage
    store = open_store(args)
    path = args.array
    if args.step:
        derived = store.table("derived")
        mine = derived[derived["sequence_id"] == args.array]
        step = resolve_step(args.array, args.step, set(mine["step"]))
        path = mine[mine["step"] == step].iloc[0]["array_path"]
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
