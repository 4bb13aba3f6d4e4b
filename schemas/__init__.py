"""Versioned schemas of the store and the raw-corpus files, shipped as package data."""
