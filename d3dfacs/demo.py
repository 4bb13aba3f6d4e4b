"""The main job, end to end, on a synthetic corpus: ``d3dfacs demo``."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

#: The paper's six steps, with every Step 2 method, in order (re-exported).
from .names import AU_MODEL, BUILD_MODEL, DEFAULT_MODEL, PIPELINE

#: Components of the AU-feature model. Step 6's default model keeps 98% of
#: the shape variance, which on the demo corpus is 4 components (80% is the
#: first: identity across 3 subjects; then the largest motions, the jaw), so
#: brow, lid and lip-corner AUs are projected away before the classifier
#: sees them. 64 components keep 99.8% there; the baseline's training folds
#: then choose how many to use (``run_baseline(components="cv")``).
AU_MODEL_COMPONENTS = 64
#: The baseline's features: the AU model's shape parameters b_X, as each
#: frame's change from its sequence's neutral frame (identity removed).
DEMO_FEATURES = f"model:{AU_MODEL}@neutral"
#: Scored too, for comparison: the AAM-tracked landmarks, the same way, with
#: the same classifier and the same folds.
COMPARISON_FEATURES = "landmarks:aam_tps@neutral"


@dataclass
class DemoResult:
    raw_dir: Path
    store_url: str
    timings_s: dict[str, float] = field(default_factory=dict)
    splits_dir: Path | None = None
    protocol: str = ""
    reports: dict[str, object] = field(default_factory=dict)


def splits_protocol(subjects) -> tuple[str, int]:
    """The demo's split: ``kfold:3`` over AUs seen in 3+ sequences, or, for a
    preset with fewer than 3 subjects (``tiny``), ``loso`` over AUs seen in
    as many sequences as there are subjects."""
    n_subjects = len(subjects)
    return ("kfold:3", 3) if n_subjects >= 3 else ("loso", max(1, n_subjects))


def build_au_model(store, *, workers: int = 2, progress: bool = False):
    """Step 6 again as the AU-feature model :data:`AU_MODEL`: the shape PCA of
    the default method's aligned meshes with :data:`AU_MODEL_COMPONENTS`
    components (no texture model: the features are b_X only)."""
    from .transforms import run
    return run(store, BUILD_MODEL, params={"name": AU_MODEL, "n_components": AU_MODEL_COMPONENTS,
                                           "texture": False},
               workers=workers, progress=progress)


def _timed(result: DemoResult, label: str, func, *args, **kwargs):
    print(f"\n== {label}", flush=True)
    started = time.perf_counter()
    value = func(*args, **kwargs)
    result.timings_s[label] = time.perf_counter() - started
    return value


def run_demo(out_dir: str | Path = "d3dfacs-demo", *, preset: str = "small", seed: int = 0,
             workers: int | None = None, progress: bool = True, difficulty: str = "paper",
             **synth_overrides) -> DemoResult:
    """Synthesise a corpus, ingest it, and run the pipeline on it.

    Parameters
    ----------
    out_dir : path
        Receives ``raw/`` (the D3DFACS-format tree) and ``store/``; a rerun
        replaces the reports and splits folders it wrote there before.
    preset : str
        Synthetic preset (``tiny``, ``small``, ...).
    seed : int
    difficulty : str
        Corpus difficulty (:mod:`d3dfacs.synth.difficulty`); ``paper``, the
        mechanisms of real captures, by default.
    workers : int
        Local worker processes for ingest and transforms.
    synth_overrides
        Passed to :func:`d3dfacs.synth.generate_corpus` (``n_frames``, ...).
    """
    from .splits.baseline import run_baseline
    from .evaluation import evaluate
    from .ingest.ingest_raw import ingest
    from .splits.make import make_splits
    from .store import Store
    from .synth import generate_corpus
    from .transforms import run

    out_dir = Path(out_dir)
    result = DemoResult(out_dir / "raw", str(out_dir / "store"))
    if not (result.raw_dir / "facs_coding.csv").exists():
        _timed(result, f"synth ({preset}, {difficulty})", generate_corpus, result.raw_dir,
               preset=preset, seed=seed, progress=progress, workers=workers,
               difficulty=difficulty, **synth_overrides)
    result.reports["ingest"] = _timed(result, "ingest", ingest, result.raw_dir,
                                      result.store_url, with_groundtruth=True,
                                      workers=workers, progress=progress)
    store = Store.open(result.store_url, mode="r+")
    for step in PIPELINE:
        report = _timed(result, step, run, store, step, workers=workers, progress=progress)
        print(report.summary_line())
        result.reports[step] = report
    result.reports["evaluate"] = _timed(
        result, "evaluate", evaluate, store.refresh(), out=out_dir / "report",
        model=DEFAULT_MODEL, frame_step=2, overwrite=True, progress=progress)
    report = _timed(result, f"{BUILD_MODEL} ({AU_MODEL}, {AU_MODEL_COMPONENTS} components)",
                    build_au_model, store, workers=workers, progress=progress)
    print(report.summary_line())
    result.reports[f"{BUILD_MODEL} {AU_MODEL}"] = report
    result.protocol, min_count = splits_protocol(store.table("subjects"))
    result.splits_dir = out_dir / f"splits_{result.protocol.replace(':', '')}"
    for features, directory, key, label in (
            (DEMO_FEATURES, result.splits_dir, "baseline", "model"),
            (COMPARISON_FEATURES, Path(f"{result.splits_dir}_landmarks"), "comparison",
             "landmarks")):
        result.reports[f"splits {key}"] = _timed(
            result, f"splits {result.protocol} ({label})", make_splits, store.refresh(),
            result.protocol, out=directory, features=features, frames="apex:2",
            min_count=min_count, overwrite=True)
        result.reports[key] = _timed(result, f"baseline ({label})", run_baseline, directory,
                                     overwrite=True)
    return result
