"""d3dfacs: a toolkit for dynamic 3D FACS data (D3DFACS, Cosker et al. ICCV 2011)."""
from __future__ import annotations

__version__ = "0.1.0"
