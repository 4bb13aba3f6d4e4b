"""Reference tables (FACS vocabulary, the paper's tables), shipped as package data."""
