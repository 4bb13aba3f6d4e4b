"""``d3dfacs sql``: DuckDB SQL over a store's catalogue tables."""
from __future__ import annotations

NAME = "sql"
ORDER = 34
HELP = "Run DuckDB SQL over the catalogue (tables: subjects, sequences, au_codes, frames, ...)."
EXAMPLES = """
  d3dfacs sql STORE "SELECT subject, count(*) AS n FROM sequences GROUP BY 1 ORDER BY 1"
  d3dfacs sql STORE "SELECT sequence_id, combo FROM sequences WHERE aus @> [1, 2]"
  d3dfacs sql STORE "SELECT sequence_id FROM sequences WHERE [1, 2] <@ aus"   # the same
  d3dfacs sql STORE "SELECT code, count(*) FROM au_codes WHERE intensity >= 'C' GROUP BY 1"
  d3dfacs sql STORE "SELECT * FROM ingest_errors" --format csv
Note: 'a @> b' is "a contains b" and 'b <@ a' the same with the operands
swapped; list_has_all(a, b) and list_has_any(a, b) are the function forms.
"""


def configure(parser) -> None:
    from ._common import add_store_arguments
    add_store_arguments(parser)
    parser.add_argument("query", metavar="SQL", help="a DuckDB query")
    parser.add_argument("--format", choices=("table", "csv", "json"), default="table")


def run(args) -> int:
    from ._common import open_store, print_table
    print_table(open_store(args).sql(args.query), args.format)
    return 0
