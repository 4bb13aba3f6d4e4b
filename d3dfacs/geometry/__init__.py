"""Geometry over arrays: triangle rasterisation, UV-to-3D images (Step 1),
Procrustes alignment and PCA. Plain functions over NumPy arrays; no store."""
