"""AU-recognition splits: make them (:func:`make_splits`), read them
(:func:`open`, :func:`load`, :func:`iter_batches`), their features and the
baseline classifier (:mod:`d3dfacs.splits.baseline`)."""
from .dataset import SplitDataset, open  # noqa: F401
from .make import *  # noqa: F401,F403
from .read import *  # noqa: F401,F403
