"""Ingest: a D3DFACS-format tree validated file by file into a store."""
from .ingest_raw import *  # noqa: F401,F403
