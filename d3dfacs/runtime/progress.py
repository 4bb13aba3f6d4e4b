"""The progress bar every long job shows: a tqdm bar, or none.

A bar is shown only when it is asked for (``progress=True``, i.e. no
``--quiet``), has something to count, and has somewhere to draw: standard
error is a terminal, or the job runs in a Jupyter kernel (a widget bar).
Logs, pipes and CI output get no bar, so they hold no carriage-return
clutter, unless ``D3DFACS_PROGRESS=always`` asks for bars there too (a CI
log that should show how far a long job got, or a test reading the bars off
standard error); ``D3DFACS_PROGRESS=never`` turns every bar off, as
``--quiet`` does. A disabled bar is tqdm's own no-op: the same calls
(``update``, ``set_postfix_str``, ``close``, iteration, ``with``) and
nothing drawn.

Every step that can take more than a few seconds draws one: the per-sequence
steps (one count per sequence), ``procrustes`` and ``build_model`` (blocks of
frames read and PCA passes), ``evaluate``, ``compile`` and ``check --deep``.
"""
from __future__ import annotations

import os
import sys
from typing import Iterable

#: Environment variable: ``always`` draws bars off a terminal too, ``never`` none.
ENV_PROGRESS = "D3DFACS_PROGRESS"


def progress_bar(label: str, *, total: int | None = None, iterable: Iterable | None = None,
                 unit: str = "seq", enabled: bool = True, **options):
    """A tqdm bar labelled ``label`` counting ``total`` ``unit`` (or ``iterable``).

    Parameters
    ----------
    label : str
        The bar's description (``"ingest"``, a step name).
    total : int, optional
        Units to count; ``len(iterable)`` when an iterable of known length is given.
    iterable : iterable, optional
        Wrap it: iterating the bar yields its items and counts them.
    unit : str
        What one count is (``"seq"``, ``"frame"``, ``"B"``).
    enabled : bool
        ``False`` (``--quiet``): never a bar.
    **options
        Further tqdm options (``unit_scale``, ``unit_divisor``).
    """
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    show = enabled and total != 0 and _can_draw() and _env() != "never"
    if _in_notebook():
        from tqdm.notebook import tqdm
    else:
        from tqdm import tqdm
    return tqdm(iterable, total=total, desc=label, unit=unit, disable=not show,
                dynamic_ncols=True, **options)


def _in_notebook() -> bool:
    """In a Jupyter kernel that can draw a widget bar (ipywidgets installed)."""
    from importlib.util import find_spec
    return "ipykernel" in sys.modules and find_spec("ipywidgets") is not None


def _env() -> str:
    return os.environ.get(ENV_PROGRESS, "").strip().lower()


def _can_draw() -> bool:
    stream = sys.stderr
    return _env() == "always" or _in_notebook() or \
        bool(getattr(stream, "isatty", lambda: False)())


def bar_callback(bar):
    """``on_block(done, total)`` (as :func:`d3dfacs.geometry.pca.streaming_pca`
    calls it) that moves ``bar`` to ``done`` of ``total``."""
    def update(done: int, total: int | None) -> None:
        if total is not None and bar.total != total:
            bar.total = total
            bar.refresh()
        bar.update(done - bar.n)
    return update
