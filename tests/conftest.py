"""Shared fixtures: a tiny synthetic corpus, generated once per test session."""
from __future__ import annotations

import pytest

#: Every pipeline step, in order: the demo's own list.
from d3dfacs.demo import PIPELINE as PIPELINE_STEPS


@pytest.fixture(scope="session")
def s3():
    """The session's loopback S3 server (``tests/s3_server.py``), shared by the
    object-storage tests; if it cannot start they fail, they never skip."""
    from s3_server import shared_s3_server
    return shared_s3_server()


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


#: The reduced "small" corpus the pipeline tests share: 2 subjects, 4
#: sequences each (three of the paper's Table 2 and a lone jaw drop), 14
#: frames, 256x320 maps, ~4K vertices. Small enough for CI, large enough for
#: registration, modelling and AU synthesis to be real problems.
PIPELINE_CORPUS = dict(preset="small", seed=0, subjects=2,
                       sequences=["26", "12+10", "1+4+15", "9+10+25"],
                       n_frames=14, resolution=(256, 320), n_vertices=4000)


@pytest.fixture(scope="session")
def pipeline_corpus(tmp_path_factory):
    """Path of the reduced small corpus (with ground truth)."""
    from d3dfacs.synth import generate_corpus
    root = tmp_path_factory.mktemp("pipeline_corpus")
    generate_corpus(root, progress=False, workers=2, **PIPELINE_CORPUS)
    return root


@pytest.fixture(scope="session")
def pipeline_store(pipeline_corpus, tmp_path_factory):
    """A store of :data:`PIPELINE_CORPUS` with every pipeline step run (with
    default parameters). Tests must not modify it: copy it first."""
    from d3dfacs.ingest.ingest_raw import ingest
    from d3dfacs.store import Store
    from d3dfacs.transforms import run
    url = tmp_path_factory.mktemp("pipeline_store") / "store"
    ingest(pipeline_corpus, url, with_groundtruth=True, workers=2, progress=False)
    store = Store.open(url, mode="r+")
    for step in PIPELINE_STEPS:
        report = run(store, step, workers=2, progress=False)
        assert not report.failed, (step, report.failed)
    for step in ("register_global", "sample_meshes"):      # LK's meshes, to compare
        report = run(store, step, params={"method": "lk"}, workers=2, progress=False)
        assert not report.failed, (step, report.failed)
    from d3dfacs import open_store
    return open_store(url)  # a StoreReader: the Store and its stages by name
