"""The dynamic 3D morphable model (Step 6): linear shape and texture models,
AU displacements, synthesis, figures."""
from .linear import *  # noqa: F401,F403
from .linear import __all__  # noqa: F401
