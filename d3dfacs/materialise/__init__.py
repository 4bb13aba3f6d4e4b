"""Materialise: a registered subset of a store as a new store or plain mesh files."""
from .subset import *  # noqa: F401,F403
from .subset import __all__  # noqa: F401
