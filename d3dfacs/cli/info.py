"""``d3dfacs info``: what a store holds, with the paper's Table 1 layout."""
from __future__ import annotations

NAME = "info"
ORDER = 31
HELP = "Summarise a store: counts, AU frequencies (as the paper's Table 1), ingest errors."
EXAMPLES = """
  d3dfacs info STORE
  d3dfacs info STORE --png au_frequencies.png     # also plot the AU frequencies
  d3dfacs info STORE --table1-csv table1.csv      # the frequency table alone, as CSV
Writes nothing to the store.
"""


def configure(parser) -> None:
    from ._common import add_store_arguments
    add_store_arguments(parser)
    parser.add_argument("--png", metavar="FILE", default=None, help="bar chart of AU frequencies")
    parser.add_argument("--table1-csv", metavar="FILE", default=None,
                        help="write the AU frequency table (au,description,total) as CSV")
    parser.add_argument("--max-errors", type=int, default=50, metavar="N",
                        help="list at most N ingest errors (default 50)")


def summary(store) -> dict:
    """Counts of a store: subjects, sequences, frames, annotations, bytes, version."""
    return {
        "catalogue version": store.catalog_version,
        "subjects": store.arrow_table("subjects").num_rows,
        "sequences": store.arrow_table("sequences").num_rows,
        "frames": store.arrow_table("frames").num_rows,
        "annotated frames": store.arrow_table("annotations").num_rows,
        "derived rows": store.arrow_table("derived").num_rows,
        "ingest errors": store.arrow_table("ingest_errors").num_rows,
        "bytes": store.nbytes(),
    }


def table1_text(table) -> str:
    """The frequency table in the paper's three-column layout, with a total row."""
    lines = [f"{'AU':>4s}  {'Description':24s} {'Total':>5s}"]
    lines += [f"{row.au:>4d}  {row.description:24s} {row.total:>5d}" for row in table.itertuples()]
    lines.append(f"{'':>4s}  {'(all AUs)':24s} {int(table['total'].sum()):>5d}")
    return "\n".join(lines)


def run(args) -> int:
    from ..ingest.ingest_raw import format_error
    from ..store.query import au_frequencies
    from ._common import open_store
    store = open_store(args)
    counts = summary(store)
    print(f"store {store.url}")
    for key, value in counts.items():
        text = f"{value / 1e6:.1f} MB" if key == "bytes" else str(value)
        print(f"  {key:18s} {text}")
    table = au_frequencies(store)
    print("\nAU frequencies (sequences containing each code; the layout of Table 1)")
    print(table1_text(table))
    if args.table1_csv:
        table.to_csv(args.table1_csv, index=False)
    errors = store.table("ingest_errors")
    if len(errors):
        print(f"\ningest errors and warnings ({len(errors)}):")
        for row in errors.head(args.max_errors).to_dict("records"):
            print("  " + format_error(row))
        if len(errors) > args.max_errors:
            print(f"  ... {len(errors) - args.max_errors} more (d3dfacs sql STORE "
                  "\"SELECT * FROM ingest_errors\")")
    if args.png:
        _plot(table, args.png)
        print(f"\nwrote {args.png}")
    return 0


def _plot(table, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axes = plt.subplots(figsize=(max(6, 0.25 * len(table)), 3.5))
    axes.bar([str(a) for a in table["au"]], table["total"], color="#4a7ab5")
    axes.set_xlabel("AU")
    axes.set_ylabel("sequences")
    axes.set_title("AU frequencies")
    axes.tick_params(axis="x", labelsize=7, rotation=90)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
