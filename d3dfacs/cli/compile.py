"""``d3dfacs compile``: compile the first job's numba kernels once per install."""
from __future__ import annotations

NAME = "compile"
ORDER = 2
HELP = ("Compile the numba kernels of synth, ingest and run rasterise into the user "
        "cache folder (once, after pip install; a later run only loads them).")
EXAMPLES = """
  pip install -e . && d3dfacs compile        # the README's setup step
  D3DFACS_NUMBA_CACHE_DIR=/shared/kernels d3dfacs compile
Runs a 3-frame synth, ingest and rasterise in a temporary folder. Running it
again only loads the cached kernels; an upgrade or an edited source file
compiles afresh. Registration kernels still compile on their first use.
"""


def configure(parser) -> None:
    pass


def run(args) -> int:
    from ..precompile import compile_kernels
    print(compile_kernels(progress=not args.quiet).summary())
    return 0
