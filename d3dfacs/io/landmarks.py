"""Landmark annotation files in the IBUG/menpo ``.pts`` format."""
from __future__ import annotations

import os

import numpy as np


def write_pts(path: str | os.PathLike, points_px: np.ndarray) -> None:
    """Write landmarks as a ``.pts`` file.

    Parameters
    ----------
    path : path-like
    points_px : (n_points, 2) float array
        ``(x, y)`` pixel positions (see ``schemas/conventions.md``).
    """
    points_px = np.asarray(points_px, dtype=np.float64)
    lines = ["version: 1", f"n_points: {len(points_px)}", "{"]
    lines += [f"{x:.3f} {y:.3f}" for x, y in points_px]
    lines.append("}")
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
