"""Where d3dfacs keeps its compiled numba kernels: a user cache folder.

numba's ``cache=True`` writes next to the source file by default, which for
an editable install is the source tree (and for a read-only site-packages
falls back to somewhere else on every run). d3dfacs points numba at one
user cache folder instead, chosen in this order:

1. ``D3DFACS_NUMBA_CACHE_DIR`` (d3dfacs's own override);
2. ``NUMBA_CACHE_DIR`` if the user already set it (numba's own override);
3. ``$XDG_CACHE_HOME/d3dfacs/numba``, else the platform's user cache
   folder + ``d3dfacs/numba`` (``~/.cache`` on Linux, ``~/Library/Caches``
   on macOS, ``%LOCALAPPDATA%`` on Windows).

numba keys each cached kernel by its source file's path, modification time
and size, so every install (each checkout or venv) compiles once, and an
edited source file recompiles.

This must run before numba is first imported, because numba reads
``NUMBA_CACHE_DIR`` once, at import: :mod:`d3dfacs` calls
:func:`configure_numba_cache` when it is imported, and every numba user in
the package imports :mod:`d3dfacs` first. If numba was imported earlier
(by the user's own code), the setting is also written into numba's live
config.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

#: d3dfacs's own override of the kernel cache folder.
ENV_OVERRIDE = "D3DFACS_NUMBA_CACHE_DIR"


def user_cache_root() -> Path:
    """The platform's per-user cache folder (XDG_CACHE_HOME honoured everywhere)."""
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    if xdg:
        return Path(xdg)
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches"
    if os.name == "nt" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"])
    return Path.home() / ".cache"


def numba_cache_dir() -> Path:
    """The folder numba's ``cache=True`` kernels go to (see the module docstring)."""
    for name in (ENV_OVERRIDE, "NUMBA_CACHE_DIR"):
        value = os.environ.get(name, "").strip()
        if value:
            return Path(value)
    return user_cache_root() / "d3dfacs" / "numba"


def configure_numba_cache() -> Path:
    """Point numba at :func:`numba_cache_dir`; returns the folder.

    Sets ``NUMBA_CACHE_DIR`` for this process and the worker processes it
    spawns (they inherit the environment), and numba's live config if numba
    is already imported.
    """
    folder = numba_cache_dir()
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    config = sys.modules.get("numba.core.config")
    if config is not None:
        config.CACHE_DIR = str(folder)
    return folder
