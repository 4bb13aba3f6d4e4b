"""Shared fixtures: a tiny synthetic corpus, generated once per test session."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_corpus_factory(tmp_path_factory):
    """Build (and cache) tiny corpora: ``tiny_corpus_factory(**overrides) -> Path``.

    Overrides are :func:`d3dfacs.synth.generate_corpus` keywords (``seed``,
    ``n_frames``, ``sequences``, ...). The same overrides return the same
    directory, so tests can share a corpus; do not modify its files.
    """
    from d3dfacs.synth import generate_corpus

    cache: dict = {}

    def make(**overrides):
        key = tuple(sorted((k, repr(v)) for k, v in overrides.items()))
        if key not in cache:
            options = {"preset": "tiny", "seed": 0, "progress": False}
            options.update(overrides)
            root = tmp_path_factory.mktemp("tiny_corpus")
            generate_corpus(root, **options)
            cache[key] = root
        return cache[key]

    return make


@pytest.fixture(scope="session")
def tiny_corpus(tiny_corpus_factory):
    """Path of the tiny preset corpus (seed 0): 2 subjects x 3 sequences x 10 frames."""
    return tiny_corpus_factory()
