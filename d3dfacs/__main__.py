"""``python -m d3dfacs``: the same as the ``d3dfacs`` command."""
import sys

from .cli import main

sys.exit(main())
