"""Readers and writers of the raw-corpus file formats (OBJ, BMP, PLY, CSV, PTS)."""
