"""Splice the benchmarks' result files into the docs.

Every ``<!-- result: NAME -->`` ... ``<!-- /result -->`` block in
``docs/*.md`` is replaced by ``docs/results/NAME.md`` (what
``benchmarks/_results.py`` wrote, its first line the command). Run after a
benchmark::

    python benchmarks/render_docs.py            # rewrite the blocks
    python benchmarks/render_docs.py --check    # exit 1 if a block is stale or missing
    python benchmarks/render_docs.py --rerender # NAME.md from NAME.json first

A block naming a result file that does not exist is an error (exit 2),
so a renamed benchmark cannot leave a figure behind silently.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- result: ([\w.-]+) -->\n)(.*?)(<!-- /result -->)", re.S)


def render(text: str, results: Path) -> tuple[str, list[str]]:
    """``text`` with every block filled; and the names whose file is missing."""
    missing: list[str] = []

    def fill(match: re.Match) -> str:
        path = results / f"{match.group(2)}.md"
        if not path.exists():
            missing.append(match.group(2))
            return match.group(0)
        return match.group(1) + path.read_text() + match.group(4)

    return BLOCK.sub(fill, text), missing


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     epilog="example: python benchmarks/render_docs.py --check")
    parser.add_argument("--docs", default=str(ROOT / "docs"), help="folder of the pages")
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if stale")
    parser.add_argument("--rerender", action="store_true",
                        help="first rewrite every docs/results/NAME.md from NAME.json "
                             "(after a change to benchmarks/_results.py's format)")
    args = parser.parse_args(argv)
    docs = Path(args.docs)
    if args.rerender and not args.check:
        from _results import render_markdown
        for record in sorted((docs / "results").glob("*.json")):
            data = json.loads(record.read_text())
            if "tables" in data:  # a result of _results.write_result
                record.with_suffix(".md").write_text(render_markdown(data))
    stale, status = [], 0
    for page in sorted(docs.glob("*.md")):
        text = page.read_text()
        new, missing = render(text, docs / "results")
        for name in missing:
            print(f"{page}: no result file docs/results/{name}.md", file=sys.stderr)
            status = 2
        if new != text:
            stale.append(page)
            if not args.check:
                page.write_text(new)
    for page in stale:
        print(("stale: " if args.check else "updated: ") + str(page))
    if status:
        return status
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
