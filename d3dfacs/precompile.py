"""Compile the numba kernels of the first job once, right after installing.

numba compiles a kernel on its first call and caches it in the user cache
folder (:mod:`d3dfacs.runtime.cachedir`), once per install. Without this step a
user's first ``d3dfacs synth`` + ``ingest`` + ``run rasterise`` spends
about 7 CPU-s of its wall time compiling the OBJ reader and the rasteriser
(issue 15, cold start; ``benchmarks/bench_cold_start.py``).
:func:`compile_kernels` takes that cost at install time instead
(``d3dfacs compile``, the README's setup step).

It runs the same code on a micro corpus (1 subject, 1 sequence, 3 frames)
in a temporary folder, in this process: every kernel those commands call is
compiled, by the code that calls it, with the argument types it passes,
which a list of signatures kept here could silently drift from. Kernels of
the other steps (the registrations) still compile on their first use.
"""
from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import D3dfacsError

log = logging.getLogger(__name__)

#: The micro corpus: sizes do not change a kernel's argument types.
MICRO = {"preset": "tiny", "subjects": 1, "sequences": 1, "n_frames": 3}


@dataclass(frozen=True)
class CompileReport:
    """What :func:`compile_kernels` did."""

    cache_dir: Path
    kernels: int
    seconds: float

    def summary(self) -> str:
        return (f"compiled the kernels of synth, ingest and run rasterise in "
                f"{self.seconds:.1f} s; {self.kernels} cached kernel(s) in {self.cache_dir}")


def compile_kernels(progress: bool = True) -> CompileReport:
    """Compile (or load, if cached) the kernels of a synth, ingest and rasterise.

    Parameters
    ----------
    progress : bool
        A bar over the three stages (synth, ingest, rasterise; ~10 s cold).

    Returns
    -------
    CompileReport

    Raises
    ------
    D3dfacsError
        The micro job did not complete (a kernel that does not compile
        shows here rather than in the user's first job).
    """
    from .runtime.cachedir import numba_cache_dir
    from .runtime.progress import progress_bar
    started = time.perf_counter()
    folder = numba_cache_dir()
    log.info("compile: kernels cached in %s", folder)
    with tempfile.TemporaryDirectory(prefix="d3dfacs-compile-") as tmp, \
            progress_bar("compile", total=len(STAGES), unit="stage", enabled=progress) as bar:
        for stage in _micro_job(Path(tmp)):
            bar.set_postfix_str(stage)
            bar.update(1)
    kernels = sum(1 for _ in folder.rglob("*.nbi")) if folder.is_dir() else 0
    return CompileReport(folder, kernels, time.perf_counter() - started)


#: The micro job's stages, in order (one count each of the bar).
STAGES = ("synth", "ingest", "run rasterise")


def _micro_job(tmp: Path):
    """Run the micro job in ``tmp``, yielding each stage's name once it is done."""
    from .ingest.ingest_raw import ingest
    from .store import Store
    from .synth import generate_corpus
    from .transforms import run
    raw, store_dir = tmp / "raw", tmp / "store"
    stage = time.perf_counter()
    generate_corpus(raw, **MICRO, progress=False, workers=1)
    log.info("compile: synth wrote the micro corpus %s in %.1f s", raw, time.perf_counter() - stage)
    yield STAGES[0]
    stage = time.perf_counter()
    report = ingest(raw, store_dir, workers=1, progress=False)
    if report.quarantined:
        raise D3dfacsError(f"compile: the micro corpus did not ingest: {report.summary()}")
    log.info("compile: ingest read %s, wrote the store %s in %.1f s", raw, store_dir,
             time.perf_counter() - stage)
    yield STAGES[1]
    stage = time.perf_counter()
    result = run(Store.open(str(store_dir), mode="r+"), "rasterise", executor="serial",
                 progress=False)
    if result.failed or result.blocked:
        raise D3dfacsError(f"compile: rasterise failed: {result.failed or result.blocked}")
    log.info("compile: run rasterise on %s in %.1f s", store_dir, time.perf_counter() - stage)
    yield STAGES[2]
