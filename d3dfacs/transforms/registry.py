"""The registry of pipeline steps: each step is a module of this package that
defines ``TRANSFORM``; modules are found by name.

Its own module, under both the package face and the runner (which looks a
step up by name), so that neither imports the other.
"""
from __future__ import annotations

import functools
import importlib
import pkgutil

from ..errors import ParameterError
from .base import Transform

_PACKAGE = __name__.rsplit(".", 1)[0]
_FRAMEWORK_MODULES = {"base", "registry", "runner", "provenance", "views", "plan", "report",
                      "sink", "execute", "executors", "commit", "aggregate"}


@functools.lru_cache(maxsize=1)
def _registry() -> dict[str, Transform]:
    found = {}
    for info in pkgutil.iter_modules(importlib.import_module(_PACKAGE).__path__):
        if info.name.startswith("_") or info.name in _FRAMEWORK_MODULES:
            continue
        module = importlib.import_module(f"{_PACKAGE}.{info.name}")
        transform = getattr(module, "TRANSFORM", None)
        if isinstance(transform, Transform):
            found[transform.name] = transform
    return found


def available() -> list[str]:
    """Names of the registered transforms, in pipeline order."""
    registry = _registry()
    return sorted(registry, key=lambda n: (registry[n].extra.get("order", 100), n))


def get_transform(name: str) -> Transform:
    """The registered transform called ``name``."""
    transform = _own_module_transform(name)
    if transform is not None:
        return transform
    try:
        return _registry()[name]
    except KeyError:
        raise ParameterError(f"no transform {name!r}; available: {available()}") from None


def _own_module_transform(name: str) -> Transform | None:
    """The transform ``name`` if its module has its name (each step's does),
    found without importing every step: the registration steps import SciPy's
    optimiser and OpenCV's flow, about 0.5 s of a ``run rasterise`` start
    (issue 15). None if there is no such module, or it defines another step."""
    if not name.isidentifier() or name.startswith("_") or name in _FRAMEWORK_MODULES:
        return None
    try:
        module = importlib.import_module(f"{_PACKAGE}.{name}")
    except ModuleNotFoundError as missing:
        if missing.name != f"{_PACKAGE}.{name}":
            raise  # the step exists but a module it imports does not
        return None
    transform = getattr(module, "TRANSFORM", None)
    return transform if isinstance(transform, Transform) and transform.name == name else None


