"""``evaluate``: every measure, table and figure of the report, in one call."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..store.schema import peak_position
from ..errors import ParameterError
from ..runtime.outdir import check_out, staged_out
from ..runtime.progress import progress_bar
from ..model.export import checkerboard
from ..registration.warp import resample
from ..transforms.base import AGGREGATE_ID
from ..names import (DEFAULT_METHOD, DONE, MODEL_PREFIX, global_step, meshes_step, model_step,
                     procrustes_step)
from ..model.api import open_model
from ..registration.template import default_template
from ..transforms.views import open_output
from . import figures as figs
from .groundtruth_steps import best_method, evaluate_chains
from .dense import (canonical_image, pooled_table, reference_warps, sample_canonical,
                    sequence_dense_errors)
from .model_quality import model_quality, stored_model_errors, subsample_vertices
from .report import headline, render_report, synthesis_section, write_table
from .sources import (METHOD_LABELS, check_methods, frame_canonical_mesh, frame_numbers,
                      has_groundtruth, missing_outputs, select_sequences,
                      step_outputs)
from .tracking import (REFERENCES, code_set, paper_scale, paper_table2, sequence_difficulty,
                       sequence_means, table2, tracking_errors)

log = logging.getLogger(__name__)

#: The phases of :func:`evaluate` its progress bar counts (``compute`` only
#: with ``compute=True``), named as in ``EvaluationResult.timings_s`` (plus
#: ``write``: the tables, figures and report.md).
PHASES = ("compute", "tracking", "dense", "model", "groundtruth_steps", "write")


def _phase_done(bar, name: str, seconds: float, what: str) -> None:
    """Count one phase on the bar; log what it read or wrote (INFO)."""
    log.info("evaluate: %s: %s (%.1f s)", name, what, seconds)
    bar.set_postfix_str(f"{name} done")
    bar.update(1)


@dataclass
class EvaluationResult:
    """What :func:`evaluate` measured and wrote.

    Attributes
    ----------
    out : Path
        The report folder.
    report_path : Path
        ``out/report.md``.
    tables : dict name -> DataFrame
        Every table written (``headline``, ``table2``, ``tracking_per_frame``,
        ``tracking_per_sequence``, ``dense_per_frame``, ``dense_per_sequence``,
        ``difficulty``, ``model_quality`` when a model was evaluated,
        ``missing``). Landmark and dense tables carry the two reference rows
        ``identity`` and ``similarity_oracle``.
    figures : dict name -> Path
        Every PNG written.
    missing : DataFrame
        ``sequence_id, step`` outputs that were missing (and not computed).
    timings_s : dict
        Seconds spent per phase.
    best : (str or None, str)
        The Step-2 method the measures favour and why
        (:func:`~.groundtruth_steps.best_method`).
    """

    out: Path
    report_path: Path
    tables: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    missing: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(
        columns=["sequence_id", "step"]))
    timings_s: dict = field(default_factory=dict)
    best: tuple = (None, "")   # (method, why): groundtruth_steps.best_method

    @property
    def headline(self) -> pd.DataFrame:
        return self.tables["headline"]

    def moved_to(self, out: Path) -> "EvaluationResult":
        """This result with its paths in ``out``: the report is written in a
        temporary folder (:func:`d3dfacs.runtime.outdir.staged_out`) renamed there."""
        return dataclasses.replace(self, out=out, report_path=out / self.report_path.name,
                                   figures={k: out / p.name for k, p in self.figures.items()})


def _open(store, writable: bool):
    from ..store import Store
    if isinstance(store, Store):
        return store
    return Store.open(store, mode="r+" if writable else "r")


def _models(store) -> dict[str, dict]:
    """Built models: name -> the ``build_model`` params of its aggregate row."""
    derived = store.table("derived")
    rows = derived[(derived["sequence_id"] == AGGREGATE_ID) & derived["step"].str.startswith(MODEL_PREFIX)
                   & (derived["status"] == DONE)]
    return {step[len(MODEL_PREFIX):]: json.loads(p or "{}")
            for step, p in zip(rows["step"], rows["params_json"])}


def compute_missing(store, sequences: pd.DataFrame, methods: Sequence[str], *,
                    model: str | None = None, model_method: str = DEFAULT_METHOD,
                    executor: str = "serial", workers: int = 2,
                    progress: bool = False) -> list:
    """Run the pipeline steps the evaluation needs where their outputs are missing.

    Only sequences that lack a step's output are run, so outputs computed
    earlier with other parameters are kept. With ``model``, the chain
    ``register_global -> sample_meshes -> procrustes -> build_model`` of
    ``model_method`` runs too (the last two are selection-wide).

    Returns
    -------
    list of d3dfacs.transforms.RunReport
    """
    from ..transforms import run

    reports = []

    def run_missing(step_label, transform, params, rows):
        todo = missing_outputs(store.refresh(), rows, [step_label])
        if len(todo):
            where = rows[rows["sequence_id"].isin(todo["sequence_id"])]
            reports.append(run(store, transform, where=where, params=params, executor=executor,
                               workers=workers, progress=progress))

    run_missing("rasterise", "rasterise", {}, sequences)
    for method in methods:
        run_missing(method, method, {}, sequences)
    if model is None:
        return reports
    everything = store.table("sequences")
    template = everything[everything["sequence_id"] == default_template(everything)]
    chain_rows = pd.concat([sequences, template]).drop_duplicates("sequence_id")
    run_missing("rasterise", "rasterise", {}, chain_rows)
    run_missing(model_method, model_method, {}, chain_rows)
    run_missing(global_step(model_method), "register_global", {"method": model_method},
                chain_rows)
    run_missing(meshes_step(model_method), "sample_meshes", {"method": model_method},
                chain_rows)
    if len(missing_outputs(store.refresh(), sequences, [procrustes_step(model_method)])):
        reports.append(run(store, "procrustes", where=sequences,
                           params={"method": model_method}, executor=executor, progress=progress))
    if model not in _models(store.refresh()):
        reports.append(run(store, "build_model", where=sequences,
                           params={"name": model, "method": model_method}, executor=executor,
                           progress=progress))
    return reports


def _figure4_panels(store, sequence: Mapping, prefixes: Mapping[str, str], dense) -> dict:
    """Images for one sequence's Figure 4 (the peak frame under each method)."""
    raw = store.zarr_root[sequence["array_prefix"]]
    frames = frame_numbers(store, sequence)
    peak = peak_position(sequence, frames)
    rows, cols = raw["texture"].shape[1:3]
    peak_mm, peak_mask = canonical_image(*frame_canonical_mesh(raw, peak), (rows, cols))
    board = checkerboard((rows, cols), squares=16)
    methods = {}
    neutral_texture = neutral_checker = None
    for method, prefix in prefixes.items():
        neutral = int(store.open_array(f"{prefix}/neutral_index")[0])
        reference_mm, reference_mask = dense.reference[neutral]
        if neutral_texture is None:
            neutral_texture = raw["texture"][neutral]
            neutral_checker = figs.canonical_checkerboard(
                np.where(reference_mask[..., None], reference_mm, np.nan))
        warp = open_output(store, prefix, "warp")[peak]
        sampled, full = sample_canonical(peak_mm, peak_mask, warp)
        shown = np.where((full & reference_mask)[..., None], sampled, np.nan)
        methods[method] = {
            "texture": open_output(store, prefix, "texture")[peak],
            "warp_checker": np.where(reference_mask[..., None], resample(board, warp), 128
                                     ).astype(np.uint8),
            "canonical_checker": figs.canonical_checkerboard(shown),
            "error_mm": dense.maps[(method, peak)]}
    return {"title": f"{sequence['sequence_id']} ({sequence['combo']}), peak frame "
                     f"{int(frames[peak])} registered to neutral",
            "neutral_texture": neutral_texture, "peak_texture": raw["texture"][peak],
            "neutral_checker": neutral_checker, "methods": methods}


def _figure4_choice(sequences: pd.DataFrame, n: int) -> list[str]:
    """Up to ``n`` sequences for Figure 4, Table-2 combos (the paper's) first."""
    table2_sets = {code_set(c) for c in paper_table2()["sequence"]}
    in_table2 = [s for s, f in zip(sequences["sequence_id"], sequences["folder"])
                 if code_set(f) in table2_sets]
    others = [s for s in sequences["sequence_id"] if s not in in_table2]
    return (in_table2 + others)[:n]


def _safe_name(sequence_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in sequence_id)


def _model_section(store, sequences: pd.DataFrame, name: str, params: Mapping, *,
                   max_components: int, n_samples: int, max_vertices: int, seed: int):
    """Model quality curves for the stored model ``name`` (see model_quality)."""

    method = params.get("method", DEFAULT_METHOD)
    model = open_model(store, name)
    trained = set(model.trained_on["sequence_id"])
    aligned = step_outputs(store, procrustes_step(method))
    chosen = sequences[sequences["sequence_id"].isin(trained & set(aligned))]
    if len(chosen) < 2:
        return None, {"note": f"Model `{name}`: fewer than 2 selected sequences have "
                              f"procrustes_{method} meshes it was trained on; no held-out "
                              "evaluation possible."}
    first = store.open_array(f"{aligned[chosen['sequence_id'].iloc[0]]}/vertices_mm")
    keep = subsample_vertices(first.shape[1], max_vertices)
    meshes = {sid: np.asarray(store.open_array(f"{aligned[sid]}/vertices_mm")[...][:, keep],
                              np.float32) for sid in chosen["sequence_id"]}
    curves, info = model_quality(meshes, dict(zip(chosen["sequence_id"], chosen["subject"])),
                                 max_components=max_components, n_samples=n_samples, seed=seed)
    full_meshes = (store.open_array(f"{aligned[sid]}/vertices_mm")[...]
                   for sid in chosen["sequence_id"])
    curves["train_reconstruction_mm"] = stored_model_errors(model, full_meshes,
                                                            curves["n_components"])
    info.update(name=name, method=method, n_sequences=int(len(chosen)),
                subsampled=bool(len(keep) < first.shape[1]),
                model_components=int(model.shape.n_components))
    return curves, info


def evaluate(store, methods=None, where=None, out="evaluation", *, model: str | None = None,
             compute: bool = False, frame_step: int = 1, figure4_sequences: int = 4,
             max_components: int = 64, n_samples: int = 100, max_vertices: int = 20000,
             seed: int = 0, executor: str = "serial", workers: int = 2,
             overwrite: bool = False, progress: bool = False) -> EvaluationResult:
    """Reproduce the paper's Section 5 quantitatively, and measure dense error.

    Parameters
    ----------
    store : d3dfacs.store.Store or str
        A store (or its URL), ingested with ground truth.
    methods : str or sequence of str, optional
        Step-2 methods to compare (default all five: lk, lk_tps, aam_tps,
        aam_flow, aam_dense); ``"lk,aam_tps"`` works too.
    where : str, dict or DataFrame, optional
        Sequence selection (as ``d3dfacs.transforms.run``'s).
    out : path-like
        Report folder: ``report.md``, ``*.csv``, ``*.parquet``, ``*.png``.
        Written all-or-nothing (:func:`d3dfacs.runtime.outdir.staged_out`): new,
        empty or, with ``overwrite``, an earlier report, replaced only once
        the new one is complete; a failure leaves it as it was.
    model : str, optional
        Evaluate this model (``build_model`` name). Default: the model named
        ``default`` if built, else the first built, else none.
    compute : bool
        Run missing pipeline steps first (store opened for writing); otherwise
        missing outputs are reported and left out.
    frame_step : int
        Dense error on every ``frame_step``-th frame (plus neutral and peak).
    figure4_sequences : int
        At most this many Figure-4 sequences (Table-2 combos first).
    max_components, n_samples, max_vertices, seed
        Model quality: largest k, specificity samples per k, vertices
        evaluated (evenly subsampled above this), random seed.
    executor, workers, progress
        For ``compute``: how ``d3dfacs.transforms.run`` runs.
    overwrite : bool
        Replace an earlier d3dfacs output at ``out``.

    Returns
    -------
    EvaluationResult

    Raises
    ------
    OutFolderError
        ``out`` holds files d3dfacs did not write, or is an earlier output
        and not ``overwrite`` (raised before any work).
    """
    target = check_out(out, overwrite=overwrite)
    phases = len(PHASES) - (0 if compute else 1)
    with staged_out(target, overwrite=overwrite) as work, \
            progress_bar("evaluate", total=phases, unit="phase", enabled=progress) as bar:
        result = _evaluate(store, methods, where, work, model=model, compute=compute,
                           frame_step=frame_step, figure4_sequences=figure4_sequences,
                           max_components=max_components, n_samples=n_samples,
                           max_vertices=max_vertices, seed=seed, executor=executor,
                           workers=workers, progress=progress, bar=bar)
    log.info("evaluate: wrote %s (%d table(s), %d figure(s))", target, len(result.tables),
             len(result.figures))
    return result.moved_to(target)


def _evaluate(store, methods, where, out: Path, *, model, compute, frame_step,
              figure4_sequences, max_components, n_samples, max_vertices, seed, executor,
              workers, progress, bar) -> EvaluationResult:
    """:func:`evaluate`'s work, writing into the existing folder ``out``."""
    timings = {}
    started = time.perf_counter()
    methods = check_methods(methods)
    if frame_step < 1:
        raise ParameterError(f"frame_step must be >= 1, got {frame_step}")
    store = _open(store, compute)
    if compute and store.mode != "r+":
        raise ParameterError("evaluate(compute=True) needs a store opened with mode='r+'")
    selected = select_sequences(store, where)
    if selected.empty:
        raise ParameterError(f"{store.url}: the selection {where!r} holds no sequences")
    with_truth = selected[[has_groundtruth(store, s) for s in selected.to_dict("records")]]
    skipped = sorted(set(selected["sequence_id"]) - set(with_truth["sequence_id"]))
    if with_truth.empty:
        raise ParameterError(f"{store.url}: no selected sequence has ground truth "
                             "(ingest a synthetic corpus with with_groundtruth=True)")
    models = _models(store)
    model_name = model or ("default" if "default" in models else next(iter(models), None))
    log.info("evaluate: reads %s: %d sequence(s) with ground truth (%d skipped), methods %s, "
             "model %s", store.url, len(with_truth), len(skipped), ", ".join(methods),
             model_name or "none")
    if compute:
        model_method = models.get(model_name, {}).get("method", DEFAULT_METHOD)
        compute_missing(store, with_truth, methods, model=model, model_method=model_method,
                        executor=executor, workers=workers, progress=progress)
        store.refresh()
        models = _models(store)
        timings["compute"] = time.perf_counter() - started
        _phase_done(bar, "compute", timings["compute"], "ran the missing steps")
    missing = missing_outputs(store, with_truth, methods)
    if model is not None and model not in models:
        missing = pd.concat([missing, pd.DataFrame([{"sequence_id": AGGREGATE_ID,
                                                     "step": model_step(model)}])],
                            ignore_index=True)
    outputs = {m: step_outputs(store, m) for m in methods}

    phase = time.perf_counter()
    per_frame = tracking_errors(store, with_truth, outputs)
    means = sequence_means(per_frame)
    t2 = table2(means)
    timings["tracking"] = time.perf_counter() - phase
    _phase_done(bar, "tracking", timings["tracking"],
                f"read the landmarks of {', '.join(methods)} for {len(means)} sequence row(s)")

    phase = time.perf_counter()
    fig4 = set(_figure4_choice(with_truth, figure4_sequences))
    dense_frames, pooled, figure_files = [], {}, {}
    for sequence in progress_bar("evaluate: dense error", iterable=with_truth.to_dict("records"),
                                 enabled=progress):
        sid = sequence["sequence_id"]
        prefixes = {m: outputs[m][sid] for m in methods if sid in outputs[m]}
        if not prefixes:
            continue
        peak = peak_position(sequence, frame_numbers(store, sequence))
        neutral = int(store.open_array(f"{next(iter(prefixes.values()))}/neutral_index")[0])
        dense = sequence_dense_errors(store, sequence,
                                      {**prefixes, **reference_warps(store, sequence, neutral)},
                                      frame_step=frame_step,
                                      keep_frames=[peak] if sid in fig4 else [])
        dense_frames.append(dense.per_frame)
        pooled.update({(sid, m): h for m, h in dense.pooled.items()})
        if sid in fig4:
            name = f"figure4_{_safe_name(sid)}"
            figs.figure4(_figure4_panels(store, sequence, prefixes, dense), out / f"{name}.png")
            figure_files[name] = f"{name}.png"
    dense_frames = (pd.concat(dense_frames, ignore_index=True) if dense_frames
                    else pd.DataFrame(columns=["sequence_id", "method", "is_neutral", "folds"]))
    dense_sequences = pooled_table(pooled, dense_frames)
    timings["dense"] = time.perf_counter() - phase
    _phase_done(bar, "dense", timings["dense"],
                f"read the warps of {len(dense_sequences)} sequence-method row(s), "
                f"wrote {len(figure_files)} Figure-4 image(s)")

    phase = time.perf_counter()
    curves, model_info = None, {"note": "No model in the store (build one with "
                                        "`d3dfacs run STORE build_model` or pass --model NAME "
                                        "--compute)."}
    if model_name is not None and model_name in models:
        curves, model_info = _model_section(store, with_truth, model_name, models[model_name],
                                            max_components=max_components, n_samples=n_samples,
                                            max_vertices=max_vertices, seed=seed)
    elif model_name is not None:
        model_info = {"note": f"Model `{model_name}` is not built (missing)."}
    timings["model"] = time.perf_counter() - phase
    _phase_done(bar, "model", timings["model"], f"model {model_name}: " + (
        "quality curves" if curves is not None else model_info.get("note", "")))

    phase = time.perf_counter()
    gt_tables, gt_figure, gt_section = evaluate_chains(store, with_truth, methods, out,
                                                       frame_step=max(frame_step, 4))
    timings["groundtruth_steps"] = time.perf_counter() - phase
    _phase_done(bar, "groundtruth_steps", timings["groundtruth_steps"],
                f"{len(gt_tables)} table(s)")
    phase = time.perf_counter()
    head = headline(methods + REFERENCES, means, pooled, dense_frames)
    best = best_method(head, methods)
    difficulty = sequence_difficulty(store, with_truth)
    tables = {"headline": head, "table2": t2, "tracking_per_frame": per_frame,
              "tracking_per_sequence": means, "dense_per_frame": dense_frames,
              "dense_per_sequence": dense_sequences, "difficulty": difficulty,
              "missing": missing}
    if curves is not None:
        tables["model_quality"] = curves
    tables.update(gt_tables)
    files = []
    for name, table in tables.items():
        files += [os.path.basename(p) for p in write_table(table, out, name).values()]

    if gt_figure:
        figure_files["groundtruth_steps"] = gt_figure
    figure_files["figure3"] = "figure3.png"
    figs.figure3(per_frame, out / "figure3.png")
    figure_files["dense_error_per_frame"] = "dense_error_per_frame.png"
    figs.dense_error_curves(dense_frames, out / "dense_error_per_frame.png")
    if curves is not None:
        figure_files["model_quality"] = "model_quality.png"
        figs.model_curves(curves, out / "model_quality.png",
                          title=f"Model '{model_info['name']}' ({model_info['method']}): "
                                f"{model_info['fold_kind']}-exclusive held-out folds")
    rows, cols = store.open_array(f"{with_truth['array_prefix'].iloc[0]}/texture").shape[1:3]
    context = {"store": store.url, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               "methods": [METHOD_LABELS[m] for m in methods], "n_sequences": len(with_truth),
               "resolution": (rows, cols), "scale": paper_scale(rows), "where": where
               if isinstance(where, str) else None, "skipped": skipped, "frame_step": frame_step}
    text = render_report(context=context, headline_table=head, table2=t2, tracking_means=means,
                         dense_sequences=dense_sequences, model_curves=curves,
                         model_info=model_info, missing=missing, figures=figure_files,
                         files=files, difficulty=difficulty)
    text += f"\n## Best Step-2 method\n\n{best[1]}\n" + gt_section
    text += synthesis_section(store, model_name if model_name in models else None, with_truth, out)
    if (out / "synthesis.png").exists():
        figure_files["synthesis"] = "synthesis.png"
    report_path = out / "report.md"
    report_path.write_text(text)
    _phase_done(bar, "write", time.perf_counter() - phase,
                f"wrote {len(files)} table file(s), {len(figure_files)} figure(s) and "
                f"report.md in {out}")
    timings["total"] = time.perf_counter() - started
    return EvaluationResult(out, report_path, tables,
                            {k: out / v for k, v in figure_files.items()}, missing, timings,
                            best)


@dataclass
class SeedsResult:
    """What :func:`evaluate_seeds` measured: per-seed results and their statistics.

    Attributes
    ----------
    out : Path
    report_path : Path
        ``out/report.md`` (the per-seed reports are in ``out/seed_<k>/``).
    per_seed : dict seed index -> EvaluationResult
    tables : dict name -> DataFrame
        ``table2_seeds`` (mean and 95% CI per method per Table-2 row, long),
        ``headline_seeds`` (the same per method per headline measure),
        ``orderings_table2``, ``orderings_headline`` (paired t over seeds),
        ``difficulty_seeds`` (per-row difficulty measures, mean over seeds).
    """

    out: Path
    report_path: Path
    per_seed: dict
    tables: dict


#: Headline measures summarised over seeds.
SEED_MEASURES = ("landmark_error_px_1024", "dense_mean_mm", "dense_share_over_1mm")


def seed_tables(results: Mapping[int, EvaluationResult]) -> dict[str, pd.DataFrame]:
    """Statistics over seeds of several :func:`evaluate` results (see SeedsResult)."""
    from .seeds import long_table, orderings, summarise
    from .tracking import TABLE2_METHODS
    t2 = long_table({k: r.tables["table2"] for k, r in results.items()}, ["combo"],
                    {f"{m}_px_1024": m for m in TABLE2_METHODS})
    head_parts = []
    for k, r in results.items():
        for measure in SEED_MEASURES:
            part = r.headline[["method", measure]].rename(columns={measure: "value"})
            head_parts.append(part.assign(measure=measure, seed=k))
    head = pd.concat(head_parts, ignore_index=True)
    methods = list(TABLE2_METHODS)
    difficulty = pd.concat([
        r.tables["table2"][["combo", "sequence_id"]].merge(
            r.tables["difficulty"], on="sequence_id").assign(seed=k)
        for k, r in results.items()], ignore_index=True)
    return {"table2_seeds": summarise(t2, ["combo"]),
            "headline_seeds": summarise(head, ["measure"]),
            "orderings_table2": orderings(t2, ["combo"], methods),
            "orderings_headline": orderings(head, ["measure"], methods),
            "difficulty_seeds": difficulty.groupby("combo", sort=False)[
                ["rigid_px_1024", "nonrigid_px_1024", "outside_span_share"]].mean().reset_index(),
            "table2_seed_values": t2}


def evaluate_seeds(stores: Sequence, out="evaluation", **kwargs) -> SeedsResult:
    """:func:`evaluate` on several corpus seeds, with means, CIs and orderings.

    Parameters
    ----------
    stores : sequence of Store or str
        The same preset synthesised with different seeds, each ingested with
        ground truth (at least 2; 3 or more for useful intervals).
    out : path-like
        ``report.md`` and the statistics tables here; each seed's full report
        in ``seed_<k>/``.
    **kwargs
        Passed to :func:`evaluate`; ``overwrite`` as there (the whole folder
        is written all-or-nothing).

    Returns
    -------
    SeedsResult
    """
    from .report import render_seeds_report
    if len(stores) < 2:
        raise ParameterError(f"evaluate_seeds needs at least 2 stores (corpus seeds), "
                             f"got {len(stores)}")
    overwrite = kwargs.pop("overwrite", False)
    target = check_out(out, overwrite=overwrite)
    with staged_out(target, overwrite=overwrite) as work:
        results = {k: evaluate(store, out=work / f"seed_{k}", **kwargs).moved_to(
                       target / f"seed_{k}") for k, store in enumerate(stores)}
        tables = seed_tables(results)
        files = []
        for name, table in tables.items():
            files += [os.path.basename(p) for p in write_table(table, work, name).values()]
        text = render_seeds_report(tables, stores=[str(getattr(s, "url", s)) for s in stores],
                                   reference=paper_table2(), files=files)
        (work / "report.md").write_text(text)
    return SeedsResult(target, target / "report.md", results, tables)
