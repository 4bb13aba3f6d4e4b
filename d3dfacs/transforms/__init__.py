"""Catalogue-level transforms: the paper's pipeline steps.

Each step is one module here that defines ``TRANSFORM`` (a
:class:`~d3dfacs.transforms.base.Transform`); modules are found by name.
Run one with :func:`run` or ``d3dfacs run STORE STEP``.
"""
from __future__ import annotations

from .base import RAW_STEP, OutputSpec, Param, Transform, fingerprint
from .registry import available, get_transform
from .runner import RunReport, run

__all__ = ["RAW_STEP", "OutputSpec", "Param", "Transform", "RunReport", "available",
           "fingerprint", "get_transform", "run"]
