"""d3dfacs: a toolkit for dynamic 3D FACS data (D3DFACS, Cosker et al. ICCV 2011)."""
from __future__ import annotations


def _version() -> str:
    """The installed distribution's version, else the source tree's ``pyproject.toml``.

    ``code_version`` in every derived row, lineage record and model comes from
    here (one source: the package metadata). A source tree that was never
    installed reads the version its ``pyproject.toml`` declares; failing both,
    ``0+unknown``.
    """
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("d3dfacs")
    except PackageNotFoundError:
        pass
    import tomllib
    from pathlib import Path
    try:
        with open(Path(__file__).resolve().parents[1] / "pyproject.toml", "rb") as f:
            project = tomllib.load(f).get("project", {})
    except (OSError, tomllib.TOMLDecodeError):
        return "0+unknown"
    return str(project["version"]) if project.get("name") == "d3dfacs" else "0+unknown"


__version__ = _version()

import warnings as _warnings

from ._compat import install as _install_moved_names
from .runtime.cachedir import configure_numba_cache as _configure_numba_cache

_install_moved_names()  # the import paths of 0.1 (d3dfacs._compat)

# Before any submodule imports numba: compiled kernels go to a user cache
# folder, not the source tree (d3dfacs.runtime.cachedir).
_configure_numba_cache()

# The bounded-error 3D-image encoding uses numcodecs filters through zarr's
# numcodecs bridge; zarr warns on every array created with one. The encoding
# is documented in schemas/image3d.md, so the warning says nothing new.
_warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3",
                         module="zarr")

#: The public entry points, imported on first use (``import d3dfacs`` stays light).
#: (Names of functions that are also submodules, like ``materialise``, are left
#: out: importing the submodule would replace the function.)
_EXPORTS = {"open_store": "access", "Store": "store", "parse_facs": "facs", "splits": None}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'd3dfacs' has no attribute {name!r}")
    import importlib
    module = importlib.import_module(f"{__name__}.{_EXPORTS[name] or name}")
    return module if _EXPORTS[name] is None else getattr(module, name)
