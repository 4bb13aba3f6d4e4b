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

#: The default demo's frames per sequence: fewer than ``full`` (the size
#: the demo had in 0.2.0), so first contact takes minutes. The synth
#: resamples each sequence's whole motion to its frames, so every subject,
#: sequence, AU, coded peak and annotated frame stays, and every step,
#: report section, split and baseline is produced. Most of the demo's CPU is
#: per frame (the five Step-2 methods, the meshes, the evaluation). The UV
#: maps keep the preset's size: at half the rows and columns the CPU fell by
#: an eighth only, while the evaluation's ranking of the methods and the AU
#: baseline moved (8 frames did not move them against 10).
DEMO_FRAMES = 8
#: ``full``: 18 frames per sequence.
FULL_FRAMES = 18


@dataclass
class DemoResult:
    raw_dir: Path
    store_url: str
    timings_s: dict[str, float] = field(default_factory=dict)
    #: CPU seconds per stage (user + system, this process and its workers).
    cpu_s: dict[str, float] = field(default_factory=dict)
    splits_dir: Path | None = None
    protocol: str = ""
    reports: dict[str, object] = field(default_factory=dict)
    #: What the corpus was made with: the one line of :func:`describe_size`.
    size: str = ""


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


def demo_size(preset: str = "small", full: bool = False) -> dict:
    """The synth overrides of the demo's corpus: ``n_frames``
    (:data:`DEMO_FRAMES`, or :data:`FULL_FRAMES` with ``full``) and the
    preset's UV map ``resolution`` (rows, cols)."""
    from .synth.presets import get_preset
    return {"n_frames": FULL_FRAMES if full else DEMO_FRAMES,
            "resolution": tuple(get_preset(preset).resolution)}


def describe_size(preset: str, size: dict) -> str:
    """One line for the demo's output: its corpus size, and what that
    shrinks against the full demo."""
    full = demo_size(preset, full=True)
    (rows, cols), (full_rows, full_cols) = size["resolution"], full["resolution"]
    line = f"demo size: {size['n_frames']} frames per sequence, {rows}x{cols} UV maps"
    if (size["n_frames"], (rows, cols)) == (full["n_frames"], (full_rows, full_cols)):
        return line + " (the full demo)"
    return line + (f" (the full demo, --full: {full['n_frames']} frames, "
                   f"{full_rows}x{full_cols}; same subjects, sequences and AUs)")


def _check_existing_corpus(raw_dir: Path, preset: str, size: dict) -> None:
    """Refuse to reuse a corpus of another size than asked for (a rerun with
    ``--full`` into the default demo's folder would silently keep it)."""
    import json
    from .errors import ParameterError
    from .synth.presets import get_preset
    manifest_path = raw_dir / "groundtruth" / "manifest.json"
    if not manifest_path.exists():
        return
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    frames = manifest["overrides"].get("n_frames") or get_preset(manifest["preset"]).n_frames
    found = (manifest["preset"], frames, tuple(manifest["resolution"]))
    asked = (preset, size["n_frames"], tuple(size["resolution"]))
    if found != asked:
        raise ParameterError(f"demo: {manifest_path} is a corpus of preset {found[0]!r}, "
                             f"{found[1]} frames, {found[2][0]}x{found[2][1]}, not the "
                             f"{asked[0]!r}, {asked[1]} frames, {asked[2][0]}x{asked[2][1]} "
                             f"asked for; use another --out or remove that folder")


def _cpu_seconds() -> float:
    """User + system CPU of this process and its finished children (the
    worker pools a stage starts and joins), s."""
    try:
        import resource
    except ImportError:                 # not on Windows: this process only
        return time.process_time()
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                         resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _timed(result: DemoResult, label: str, func, *args, **kwargs):
    # CPU beside wall: on a shared machine the wall time says more about the
    # load than about the demo.
    print(f"\n== {label}", flush=True)
    started, cpu_started = time.perf_counter(), _cpu_seconds()
    value = func(*args, **kwargs)
    result.timings_s[label] = time.perf_counter() - started
    result.cpu_s[label] = _cpu_seconds() - cpu_started
    return value


def run_demo(out_dir: str | Path = "d3dfacs-demo", *, preset: str = "small", seed: int = 0,
             workers: int | None = None, progress: bool = True, difficulty: str = "paper",
             full: bool = False, **synth_overrides) -> DemoResult:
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
    full : bool
        The full-size corpus (:func:`demo_size`): :data:`FULL_FRAMES` frames
        per sequence instead of the default :data:`DEMO_FRAMES`.
    synth_overrides
        Passed to :func:`d3dfacs.synth.generate_corpus` (``n_frames``,
        ``resolution``, ...); they win over the size ``full`` picks.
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
    synth_overrides = {**demo_size(preset, full), **synth_overrides}
    result.size = describe_size(preset, synth_overrides)
    print(result.size, flush=True)
    _check_existing_corpus(result.raw_dir, preset, synth_overrides)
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
