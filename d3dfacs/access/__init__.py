"""The reading side: a store's stages as xarray, by sequence and stage name."""
from .front import *  # noqa: F401,F403
from .front import __all__  # noqa: F401
