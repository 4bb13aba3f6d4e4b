"""Shared fixtures: one session-wide family of synthetic corpora and stores.

Every corpus and store is built once per session by
:class:`d3dfacs.testing.StoreFamily` (the builders the benchmarks use too)
and shared read-only; a test that modifies one copies it first
(``store_family.copy(path, tmp_path / "store")``).
"""
from __future__ import annotations

import pytest

from d3dfacs.testing import (LK_MODEL_CHAIN, PIPELINE_CORPUS, PIPELINE_STEPS, REFERENCE_CORPUS,
                             StoreFamily)


#: Fixtures that make a test slow: the pipeline-sized stores (minutes of CPU
#: once per session), the loopback S3 server, a Dask cluster and a browser
#: (processes of their own). A test that asks for one, directly or through
#: another fixture, is in the slow tier (``pytest -m slow``).
SLOW_FIXTURES = {"pipeline_corpus", "pipeline_store", "s3", "cluster", "browser"}


#: Session stores that take seconds to minutes to build, and the pytest-xdist
#: group of the tests that need each (the first that applies): a group runs on
#: one worker, so each store is built once per run.
SHARED_STORE_GROUPS = (({"pipeline_corpus", "pipeline_store"}, "pipeline"),
                       ({"lk_model_store"}, "lk_model"),
                       ({"reference_store"}, "reference"))


def pytest_collection_modifyitems(config, items):
    """Mark every test that needs a :data:`SLOW_FIXTURES` fixture ``slow``, so
    that ``pytest -m "not slow"`` (the fast tier) never builds one; and give
    each test its pytest-xdist group (``--dist loadgroup``, pyproject's
    addopts): the tests of each :data:`SHARED_STORE_GROUPS` store one group,
    every other test its module's, so that each session store and each
    module fixture is built once, on one worker."""
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if SLOW_FIXTURES & names:
            item.add_marker(pytest.mark.slow)
        group = next((g for fixtures, g in SHARED_STORE_GROUPS if fixtures & names),
                     item.nodeid.split("::")[0])
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def s3():
    """The session's loopback S3 server (``tests/s3_server.py``), shared by the
    object-storage tests; if it cannot start they fail, they never skip."""
    from s3_server import shared_s3_server
    return shared_s3_server()


@pytest.fixture(scope="session")
def store_family(tmp_path_factory) -> StoreFamily:
    """The session's corpora and stores, each built on first use."""
    return StoreFamily(tmp_path_factory.mktemp("family"))


@pytest.fixture(scope="session")
def tiny_corpus_factory(store_family):
    """Build (and cache) tiny corpora: ``tiny_corpus_factory(**overrides) -> Path``.

    Overrides are :func:`d3dfacs.synth.generate_corpus` keywords (``seed``,
    ``n_frames``, ``sequences``, ...; preset tiny, seed 0 unless given). The
    same overrides return the same directory, so tests can share a corpus;
    do not modify its files.
    """
    return store_family.corpus


@pytest.fixture(scope="session")
def tiny_corpus(tiny_corpus_factory):
    """Path of the tiny preset corpus (seed 0): 2 subjects x 3 sequences x 10 frames."""
    return tiny_corpus_factory()


@pytest.fixture(scope="session")
def reference_store(store_family):
    """:data:`d3dfacs.testing.REFERENCE_CORPUS` ingested (no ground truth) and
    rasterised, in process. Do not modify it: copy it."""
    return store_family.store(REFERENCE_CORPUS, ["rasterise"])


@pytest.fixture(scope="session")
def lk_model_store(store_family):
    """The reference store run on through :data:`d3dfacs.testing.LK_MODEL_CHAIN`
    (LK's registration up to ``model_default``). Do not modify it: copy it."""
    return store_family.store(REFERENCE_CORPUS, LK_MODEL_CHAIN)


@pytest.fixture(scope="session")
def pipeline_corpus(store_family):
    """Path of :data:`d3dfacs.testing.PIPELINE_CORPUS` (with ground truth)."""
    return store_family.corpus(workers=2, **PIPELINE_CORPUS)


@pytest.fixture(scope="session")
def pipeline_store(store_family, pipeline_corpus):
    """A store of :data:`d3dfacs.testing.PIPELINE_CORPUS` with every pipeline
    step run (default parameters) and LK's global registration and meshes.
    Tests must not modify it: copy it. A StoreReader (the Store and its
    stages by name)."""
    from d3dfacs import open_store
    url = store_family.store(PIPELINE_CORPUS, PIPELINE_STEPS, with_groundtruth=True, workers=2)
    return open_store(url)


@pytest.fixture()
def store_copy(reference, tmp_path):
    """A writable copy of the requesting module's ``reference`` store (each
    module that uses it defines ``reference``)."""
    import shutil
    path = tmp_path / "store"
    shutil.copytree(reference, path)
    return path
