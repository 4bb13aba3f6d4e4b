"""Builders of the synthetic corpora and stores that the tests and benchmarks share.

Everything here is deterministic: the same parameters write the same corpus
and the same store, so a store built once can stand in for every test that
asks for those parameters. The test suite builds each store once per session
(``tests/conftest.py``, through :class:`StoreFamily`); a test that modifies a
store works on a :meth:`StoreFamily.copy` of it.

The named parameter sets are the ones the tests use:

- :data:`TINY_CORPUS`: the tiny preset, 2 subjects x 3 sequences x 10 frames.
- :data:`REFERENCE_CORPUS`: tiny, 2 subjects x 2 sequences ("12", "26+25") x
  4 frames: the ingested-and-rasterised reference store of the fault, S3,
  Dask and checksum tests.
- :data:`PIPELINE_CORPUS`: the reduced "small" corpus that every pipeline
  step runs on (:func:`build_pipeline_store`).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping, Sequence, Union

from .errors import StoreError
from .names import PIPELINE

#: The tiny preset (seed 0): 2 subjects x 3 sequences x 10 frames.
TINY_CORPUS: dict = dict(preset="tiny", seed=0)

#: 2 subjects x ("12", "26+25") x 4 frames of the tiny preset.
REFERENCE_CORPUS: dict = dict(preset="tiny", seed=0, n_frames=4, subjects=2,
                              sequences=["12", "26+25"])

#: The reduced "small" corpus the pipeline tests share: 2 subjects, 4
#: sequences each (three of the paper's Table 2 and a lone jaw drop), 14
#: frames, 256x320 maps, ~4K vertices. Small enough for CI, large enough for
#: registration, modelling and AU synthesis to be real problems.
PIPELINE_CORPUS: dict = dict(preset="small", seed=0, subjects=2,
                             sequences=["26", "12+10", "1+4+15", "9+10+25"],
                             n_frames=14, resolution=(256, 320), n_vertices=4000)

#: Every pipeline step with default parameters, then LK's global registration
#: and meshes (to compare with the default method's).
PIPELINE_STEPS: tuple = (*PIPELINE, ("register_global", {"method": "lk"}),
                         ("sample_meshes", {"method": "lk"}))

#: The cheapest chain to a model: rasterise, LK's registration, its meshes,
#: Procrustes and the model (``model_default`` from LK's meshes).
LK_MODEL_CHAIN: tuple = (("rasterise", {}), ("lk", {}), ("register_global", {"method": "lk"}),
                         ("sample_meshes", {"method": "lk"}), ("procrustes", {"method": "lk"}),
                         ("build_model", {"method": "lk"}))

#: A step: its name (default parameters) or ``(name, params)``.
Step = Union[str, "tuple[str, Mapping]"]


def build_corpus(root: "str | os.PathLike", workers: int = 1, **params) -> Path:
    """Write a synthetic corpus at ``root``; ``params`` are
    :func:`d3dfacs.synth.generate_corpus` keywords (preset tiny, seed 0 unless
    given). Returns ``root`` as a Path."""
    from .synth import generate_corpus
    options = {"preset": "tiny", "seed": 0, **params}
    generate_corpus(root, progress=False, workers=workers, **options)
    return Path(root)


def run_steps(url: "str | os.PathLike", steps: Iterable[Step], *, workers: int = 1) -> Path:
    """Run ``steps`` in order on the store at ``url`` (in this process when
    ``workers`` is 1, else on that many processes); raise a
    :class:`~d3dfacs.errors.StoreError` naming the store, the step and the
    failed sequences if any fails (a fixture must not hand on half a store)."""
    from .store import Store
    from .transforms import run
    store = Store.open(url, mode="r+")
    for step in steps:
        name, params = (step, {}) if isinstance(step, str) else step
        executor = {"executor": "serial"} if workers == 1 else {"workers": workers}
        report = run(store, name, params=dict(params), progress=False, **executor)
        if report.failed:
            raise StoreError(f"{url}: step {name} {dict(params)} failed on "
                             f"{sorted(report.failed)}: {next(iter(report.failed.values()))}")
        store = store.refresh()
    return Path(url)


def build_store(corpus: "str | os.PathLike", url: "str | os.PathLike", *,
                steps: Sequence[Step] = (), with_groundtruth: bool = False,
                workers: int = 1) -> Path:
    """Ingest ``corpus`` into a new store at ``url``, then run ``steps``
    (:func:`run_steps`). Returns ``url`` as a Path; a quarantined sequence
    raises :class:`~d3dfacs.errors.StoreError`."""
    from .ingest.ingest_raw import ingest
    report = ingest(corpus, url, with_groundtruth=with_groundtruth, workers=workers,
                    progress=False)
    if report.quarantined:
        raise StoreError(f"{url}: ingest of {corpus} quarantined {sorted(report.quarantined)}")
    return run_steps(url, steps, workers=workers)


def build_pipeline_store(root: "str | os.PathLike", *, workers: int = 2) -> Path:
    """:data:`PIPELINE_CORPUS` at ``root/raw``, ingested with ground truth into
    ``root/store`` and run through :data:`PIPELINE_STEPS`. Returns the store's
    path. About 200 CPU-s."""
    root = Path(root)
    build_corpus(root / "raw", workers=workers, **PIPELINE_CORPUS)
    return build_store(root / "raw", root / "store", steps=PIPELINE_STEPS,
                       with_groundtruth=True, workers=workers)


def _key(params: Mapping) -> tuple:
    return tuple(sorted((k, repr(v)) for k, v in params.items()))


def _corpus_key(params: Mapping) -> tuple:
    """``params`` of :func:`build_corpus` with its defaults, as a key."""
    return _key({"preset": "tiny", "seed": 0, **params})


def _steps_key(steps: Sequence[Step]) -> tuple:
    """``steps`` as a hashable, order-kept key ("x" and ("x", {}) are one step)."""
    return tuple((s, ()) if isinstance(s, str) else (s[0], _key(s[1])) for s in steps)


class StoreFamily:
    """Corpora and stores built once under ``root`` and shared.

    :meth:`corpus` and :meth:`store` return the same folder for the same
    parameters, so callers must not modify what they return: a caller that
    writes takes a :meth:`copy`. A store whose steps extend a cached store's
    steps is built on a copy of that store, so a shared prefix (ingest,
    rasterise) runs once for the whole family.
    """

    def __init__(self, root: "str | os.PathLike"):
        self.root = Path(root)
        self._built: dict = {}

    def _folder(self, kind: str) -> Path:
        folder = self.root / f"{kind}{len(self._built)}"
        folder.mkdir(parents=True)
        return folder

    def corpus(self, workers: int = 1, **params) -> Path:
        """The corpus of :func:`build_corpus` ``params`` (written on first use;
        ``workers`` does not change the bytes)."""
        key = ("corpus", _corpus_key(params))
        if key not in self._built:
            self._built[key] = build_corpus(self._folder("corpus"), workers=workers, **params)
        return self._built[key]

    def store(self, corpus: Mapping, steps: Sequence[Step] = (), *,
              with_groundtruth: bool = False, workers: int = 1) -> Path:
        """The store of ``corpus`` (:func:`build_corpus` parameters), ingested
        and run through ``steps`` (built on first use, from the longest
        cached prefix of ``steps``; ``workers`` does not change the bytes)."""
        steps = tuple(steps)
        key = ("store", _corpus_key(corpus), with_groundtruth, _steps_key(steps))
        if key in self._built:
            return self._built[key]
        cached = [n for n in range(1, len(steps))
                  if key[:3] + (_steps_key(steps[:n]),) in self._built]
        if len(steps) > 1 and not cached:    # the first step is the one most often shared
            self.store(corpus, steps[:1], with_groundtruth=with_groundtruth, workers=workers)
            cached = [1]
        url = self._folder("store") / "store"
        if cached:       # go on from a copy of the longest cached prefix
            self.copy(self._built[key[:3] + (_steps_key(steps[:cached[-1]]),)], url)
            run_steps(url, steps[cached[-1]:], workers=workers)
        else:
            build_store(self.corpus(workers=workers, **corpus), url, steps=steps,
                        with_groundtruth=with_groundtruth, workers=workers)
        self._built[key] = url
        return url

    @staticmethod
    def copy(source: "str | os.PathLike", dest: "str | os.PathLike") -> Path:
        """A private copy of a shared corpus or store, to modify."""
        return Path(shutil.copytree(source, dest))


# -- planted face meshes (the rigid and non-rigid ICP tests and benchmark) --------

#: Nose, brows, eye sockets, cheeks, lips, chin of :func:`face_mesh`:
#: ``(x mm, y mm, amplitude mm, sigma mm)`` Gaussian bumps on an ellipsoid.
FACE_FEATURES = [(0, 5, 18, 10), (-30, 35, 5, 9), (30, 35, 5, 9), (-30, 22, -7, 10),
                 (30, 22, -7, 10), (-40, -15, 6, 14), (40, -15, 6, 14), (0, -38, 5, 7),
                 (0, -50, 4, 6), (0, -72, 8, 12)]


def face_mesh(spacing: float = 4.0):
    """A 140 x 180 mm height-field face on a grid of ``spacing`` mm.

    Returns
    -------
    vertices : (n, 3) float64 mm; faces : (f, 3) int64
    """
    import numpy as np
    x, y = np.meshgrid(np.arange(-70, 70 + 1e-9, spacing), np.arange(-90, 90 + 1e-9, spacing))
    z = 50 * np.sqrt(np.clip(1 - (x / 110) ** 2 - (y / 140) ** 2, 0.05, 1))
    for cx, cy, a, s in FACE_FEATURES:
        z += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))
    idx = np.arange(x.size).reshape(x.shape)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    faces = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces


def drop_disc(vertices, faces, centre, radius):
    """The faces whose centroid is outside a disc (x, y) of ``radius`` mm: a hole."""
    import numpy as np
    centroid = vertices[faces].mean(axis=1)[:, :2]
    return faces[np.linalg.norm(centroid - np.asarray(centre), axis=1) > radius]


def planted_deformation(vertices, faces):
    """A smooth planted deformation of :func:`face_mesh`: bumps of 3-5 mm along
    the normal, broad bumps and a bend in depth (max about 8 mm)."""
    import numpy as np
    import trimesh
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    x, y, _ = vertices.T

    def bump(cx, cy, a, s):
        return a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))

    along_normal = bump(25, -30, 5, 18) + bump(-30, 10, -4, 20) + bump(0, 50, 3, 15)
    depth = 0.6 * (bump(25, -30, 5, 30) + bump(-30, 10, -4, 30) + 3 * (x / 70) ** 2)
    return vertices + along_normal[:, None] * normals + depth[:, None] * [0.0, 0.0, 1.0]
