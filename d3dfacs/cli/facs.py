"""``d3dfacs facs``: parse a FACS string and print its canonical form and names."""
from __future__ import annotations

NAME = "facs"
ORDER = 10
HELP = "Parse FACS code strings: print the canonical form and each code's name."
EXAMPLES = """
  d3dfacs facs "20+16+25+26"        # -> 16+20+25+26, with names
  d3dfacs facs "1C+R2B+L12"         # intensities and laterality are kept
  d3dfacs facs --list               # the whole FACS 2002 vocabulary
"""


def configure(parser) -> None:
    parser.add_argument("strings", nargs="*", metavar="FACS",
                        help="FACS strings such as '1+2+4' or 'L12C+25'")
    parser.add_argument("--list", action="store_true",
                        help="print the FACS 2002 vocabulary")


def run(args) -> int:
    from ..facs import describe, parse_facs, vocabulary
    if args.list:
        print(vocabulary().to_string())
        return 0
    if not args.strings:
        print("give a FACS string, e.g. d3dfacs facs \"1+2+4\"")
        return 2
    for text in args.strings:
        combo = parse_facs(text)
        print(combo.canonical)
        print(describe(combo).to_string(index=False))
    return 0
