"""Old import paths, kept for one release (see CHANGELOG.md).

Modules that moved into the packages of 0.2 (``d3dfacs.raster`` is now
``d3dfacs.geometry.raster``, ...) still import under their old names: a
meta-path finder hands back the module itself, so ``import d3dfacs.raster``
and ``import d3dfacs.geometry.raster`` are one object (a patch through
either name is seen by both), with a ``DeprecationWarning`` naming the new
path. The tree holds no shim files.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: Old module -> where it lives now.
MOVED = {
    "d3dfacs._cachedir": "d3dfacs.runtime.cachedir",
    "d3dfacs.parallel": "d3dfacs.runtime.parallel",
    "d3dfacs.outdir": "d3dfacs.runtime.outdir",
    "d3dfacs.catalogue": "d3dfacs.store.schema",
    "d3dfacs.catalogue_view": "d3dfacs.store.current",
    "d3dfacs.query": "d3dfacs.store.query",
    "d3dfacs.check": "d3dfacs.store.check",
    "d3dfacs.subset": "d3dfacs.store.subset",
    "d3dfacs.raster": "d3dfacs.geometry.raster",
    "d3dfacs.image3d": "d3dfacs.geometry.image3d",
    "d3dfacs.procrustes": "d3dfacs.geometry.procrustes",
    "d3dfacs.pca": "d3dfacs.geometry.pca",
    "d3dfacs.model_api": "d3dfacs.model.api",
    "d3dfacs.model_figures": "d3dfacs.model.figures",
    "d3dfacs.mesh_export": "d3dfacs.materialise.mesh_export",
    "d3dfacs.splits_dataset": "d3dfacs.splits.dataset",
    "d3dfacs.features": "d3dfacs.splits.features",
    "d3dfacs.baseline": "d3dfacs.splits.baseline",
}


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old name of :data:`MOVED` and loads the module it moved to."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        warnings.warn(f"{spec.name} moved to {MOVED[spec.name]}; the old name goes in 0.3",
                      DeprecationWarning, stacklevel=3)
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module) -> None:
        pass  # already executed under its new name


def install() -> None:
    """Put the finder on ``sys.meta_path`` once."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
