"""``python -m d3dfacs.cli``: the same as the ``d3dfacs`` command."""
import sys

from . import main

sys.exit(main())
