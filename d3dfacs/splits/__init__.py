"""AU-recognition splits: make them (:func:`make_splits`), read them
(:func:`open`, :func:`load`), their features and the baseline classifier."""
from .make import *  # noqa: F401,F403
