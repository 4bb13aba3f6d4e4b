"""The evaluation report: headline table, CSV + Parquet tables, ``report.md``."""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..runtime.log import format_bytes
from .dense import ErrorHistogram, merge_histograms
from .sources import METHOD_LABELS
from .tracking import REFERENCE_LABELS

log = logging.getLogger(__name__)

#: Labels of the methods and of the reference rows.
LABELS: dict[str, str] = {**METHOD_LABELS, **REFERENCE_LABELS}

HEADLINE_COLUMNS = ["method", "label", "n_sequences", "landmark_error_px_1024",
                    "dense_mean_mm", "dense_p95_mm", "dense_max_mm", "dense_share_over_1mm",
                    "folds_per_frame", "folds_total"]


def headline(methods: Sequence[str], tracking_means: pd.DataFrame,
             pooled: Mapping[tuple[str, str], ErrorHistogram],
             dense_frames: pd.DataFrame) -> pd.DataFrame:
    """One row per method: the report's opening table.

    Parameters
    ----------
    methods : sequence of str
    tracking_means : DataFrame
        :func:`d3dfacs.evaluation.tracking.sequence_means`.
    pooled : mapping (sequence_id, method) -> ErrorHistogram
        Dense errors pooled over each sequence's non-neutral frames.
    dense_frames : DataFrame
        Per-frame dense rows (for folds).

    Returns
    -------
    DataFrame
        :data:`HEADLINE_COLUMNS`. ``landmark_error_px_1024`` is the mean of
        the per-sequence Table-2 means; the dense figures pool every
        measured pixel of every non-neutral frame of every sequence;
        ``folds_per_frame`` is the mean over those frames.
    """
    rows = []
    for method in methods:
        means = tracking_means[tracking_means["method"] == method]
        hist = merge_histograms(h for (s, m), h in pooled.items() if m == method)
        summary = hist.summary()
        frames = dense_frames[(dense_frames["method"] == method) & ~dense_frames["is_neutral"]] \
            if len(dense_frames) else dense_frames
        sequences = set(means["sequence_id"]) | {s for (s, m) in pooled if m == method}
        rows.append({
            "method": method, "label": LABELS.get(method, method),
            "n_sequences": len(sequences),
            "landmark_error_px_1024": float(means["mean_error_px_1024"].mean())
            if len(means) else np.nan,
            "dense_mean_mm": summary["mean_mm"], "dense_p95_mm": summary["p95_mm"],
            "dense_max_mm": summary["max_mm"], "dense_share_over_1mm": summary["share_over_1mm"],
            "folds_per_frame": float(frames["folds"].mean()) if len(frames) else np.nan,
            "folds_total": int(frames["folds"].sum()) if len(frames) else 0})
    return pd.DataFrame(rows, columns=HEADLINE_COLUMNS)


def write_table(table: pd.DataFrame, out_dir: "str | os.PathLike", name: str) -> dict[str, str]:
    """Write ``name.csv`` and ``name.parquet``; returns their paths."""
    out_dir = Path(out_dir)
    paths = {"csv": str(out_dir / f"{name}.csv"), "parquet": str(out_dir / f"{name}.parquet")}
    table.to_csv(paths["csv"], index=False)
    table.to_parquet(paths["parquet"], index=False)
    log.debug("evaluate: wrote %s (%d rows) as %s.csv, %s.parquet (%s)", name, len(table),
              name, name, format_bytes(sum(os.path.getsize(p) for p in paths.values())))
    return paths


def _cell(value, digits: int) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if math.isnan(value):
            return "-"
        return f"{value:.{digits}f}"
    return str(value).replace("|", "\\|")


def markdown_table(table: pd.DataFrame, digits: int = 2,
                   columns: Mapping[str, str] | None = None) -> str:
    """A GitHub-flavoured Markdown table (``columns`` renames headers)."""
    if table.empty:
        return "(no rows)\n"
    names = [(columns or {}).get(c, c) for c in table.columns]
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    for row in table.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v, digits) for v in row) + " |")
    return "\n".join(lines) + "\n"


HEADLINE_HEADERS = {
    "method": "method", "label": "name", "n_sequences": "sequences",
    "landmark_error_px_1024": "landmark error (px @1024)",
    "dense_mean_mm": "dense mean (mm)", "dense_p95_mm": "dense p95 (mm)",
    "dense_max_mm": "dense max (mm)", "dense_share_over_1mm": "share > 1 mm",
    "folds_per_frame": "folds (px/frame)", "folds_total": "folds (px, total)"}

TABLE2_HEADERS = {
    "combo": "AU sequence", "sequence_id": "store sequence",
    "aam_tps_px_1024": "AAM-TPS (ours)", "lk_px_1024": "LK (ours)",
    "lk_tps_px_1024": "LK+TPS (ours)", "aam_flow_px_1024": "AAM+flow (ours)",
    "aam_dense_px_1024": "AAM+dense (ours)",
    "paper_aam_tps_px": "AAM-TPS (paper)", "paper_lk_px": "LK (paper)",
    "lk_over_aam_tps": "LK/AAM (ours)", "paper_lk_over_aam_tps": "LK/AAM (paper)"}


REFERENCE_NOTE = (
    "Two reference rows frame every method: **no registration** (the identity warp: "
    "what a method that does nothing scores) and the **similarity oracle** (the best "
    "similarity transform fitted to the *ground-truth* landmarks of each frame; it uses "
    "the truth, so no method can run it: it removes the rigid motion exactly and leaves "
    "all of the expression).")

DIFFICULTY_NOTE = (
    "From the true landmarks (px @1024): `rigid_px_1024`, how far the best similarity "
    "(neutral -> frame) moves them; `nonrigid_px_1024`, what is left after it (the "
    "expression); `outside_span_share`, the share of the similarity-free landmark "
    "variance outside the span of the annotated frames' shapes (what an AAM trained on "
    "them cannot represent).")


def render_report(*, context: Mapping, headline_table: pd.DataFrame, table2: pd.DataFrame,
                  tracking_means: pd.DataFrame, dense_sequences: pd.DataFrame,
                  model_curves: pd.DataFrame | None, model_info: Mapping | None,
                  missing: pd.DataFrame, figures: Mapping[str, str],
                  files: Sequence[str], difficulty: pd.DataFrame | None = None,
                  sections: Sequence[tuple[str, str]] = ()) -> str:
    """The text of ``report.md``.

    Parameters
    ----------
    context : mapping
        ``store``, ``created``, ``methods``, ``n_sequences``, ``resolution``
        ((rows, cols)), ``scale`` (px factor to 1024 rows), ``where``,
        ``skipped`` (sequences without ground truth), ``frame_step``.
    figures : mapping name -> file name (relative to the report)
    files : file names of the tables
    difficulty : DataFrame, optional
        :func:`d3dfacs.evaluation.tracking.sequence_difficulty`.
    sections : sequence of (title, markdown)
        Further sections (e.g. other evaluation modules), before "Files".
    """
    def link(name):
        return f"![{name}]({figures[name]})" if name in figures else "(not drawn)"

    rows, cols = context["resolution"]
    where = f" selected by `{context['where']}`" if context.get("where") else ""
    blocks = [
        "# d3dfacs evaluation report",
        f"Store `{context['store']}`, {context['n_sequences']} sequence(s){where}, methods "
        f"{', '.join(context['methods'])}; UV maps {rows}x{cols}. Created {context['created']}. "
        "Definitions of every measure and file: `schemas/evaluation.md`.",
        "## Headline",
        f"Landmark errors are mean Euclidean px **scaled to 1024x1280** (x {context['scale']:.3g}"
        f" = 1024/{rows}), averaged over sequences; dense errors are mm on the ground-truth "
        "canonical face surface, pooled over every measured pixel of every non-neutral frame; "
        "folds are pixels of the neutral face where the warp's Jacobian determinant is <= 0. "
        + REFERENCE_NOTE,
        markdown_table(headline_table, 3, HEADLINE_HEADERS),
    ]
    if len(missing):
        counts = missing.groupby("step")["sequence_id"].count()
        blocks.append("**Missing pipeline outputs** (not evaluated; rerun with `--compute`): "
                      + ", ".join(f"{step} ({n} sequence(s))" for step, n in counts.items()))
    if context.get("skipped"):
        blocks.append(f"Sequences without ground truth (skipped): {', '.join(context['skipped'])}")
    step = context.get("frame_step", 1)
    blocks += [
        "## Table 2: landmark tracking error, ours beside the paper's",
        "Mean Euclidean error (px @1024x1280) between tracked and ground-truth landmarks "
        "over the frames of each sequence that were **not annotated** (at the 3 annotated "
        "frames the AAM returns the annotations, its training data; those frames are in "
        "`annotated_error_px_1024` of the per-sequence table). Protocol as the paper's: a per-sequence AAM "
        "trained on 3 annotated frames, points initialised on the first annotated frame "
        "for both the AAM and LK. A store sequence matches a Table-2 row when its folder "
        "has the same AU numbers.",
        markdown_table(table2, 1, TABLE2_HEADERS) if len(table2)
        else "(the store holds none of the 8 Table-2 combos)",
        "### Every sequence",
        markdown_table(tracking_means.drop(columns=["subject", "folder"]), 2),
        "### How hard each sequence is",
        DIFFICULTY_NOTE,
        markdown_table(difficulty, 3) if difficulty is not None else "(not measured)",
        "## Figure 3: tracking error per frame", link("figure3"),
        "## Dense correspondence error",
        "For each neutral-frame pixel p: ||C_t(w_t(p)) - C_n(p)|| in mm, with C the frames' "
        "ground-truth canonical images and w_t the method's warp; measured where the neutral "
        "frame covers p and frame t covers all four bilinear neighbours of w_t(p)"
        + (f"; every {step}th frame" if step > 1 else "") + ". Pooled over non-neutral frames.",
        markdown_table(dense_sequences, 3), link("dense_error_per_frame"),
        "## Figure 4: peak frames registered to neutral",
        "Per sequence: the registered peak texture; a UV checkerboard pulled through the "
        "warp (how the warp moves pixels; folds mirror squares); the canonical checkerboard "
        "(6 deg x 10 mm squares on the true face surface) that the registered pixels really "
        "show (a perfect registration reproduces the neutral's, top row); and the dense "
        "error heat-map (0-5 mm, saturating).",
    ]
    blocks += [link(name) for name in sorted(figures) if name.startswith("figure4")]
    blocks.append("## Model quality")
    if model_curves is None:
        blocks.append((model_info or {}).get("note", "No model evaluated."))
    else:
        info = dict(model_info or {})
        blocks += [f"Model `{info.get('name')}` (method {info.get('method')}, "
                   f"{info.get('model_components')} stored components): "
                   f"{info.get('n_training_frames')} frames of {info.get('n_sequences')} "
                   f"sequences, {info.get('n_vertices')} vertices evaluated"
                   f"{' (evenly subsampled)' if info.get('subsampled') else ''}. Held-out "
                   f"folds: {info.get('fold_kind')}-exclusive, {len(info.get('folds', []))} "
                   "fold(s). Errors are mean per-vertex Euclidean distances (mm) between "
                   "Procrustes-aligned meshes; `train_reconstruction_mm` is the stored model "
                   "on its own training meshes.",
                   markdown_table(model_curves, 3), link("model_quality")]
    for title, body in sections:
        blocks += [f"## {title}", body]
    blocks += ["## Files", "\n".join(f"- `{name}`" for name in files)]
    return "\n\n".join(b.rstrip("\n") for b in blocks) + "\n"


def _ci_wide(summary: pd.DataFrame, key: str, methods: Sequence[str], digits: int) -> pd.DataFrame:
    from .seeds import ci_text
    rows = {}
    for r in summary.itertuples(index=False):
        rows.setdefault(getattr(r, key), {})[r.method] = ci_text(r.mean, r.ci_low, r.ci_high,
                                                                 digits)
    return pd.DataFrame([{key: k, **{LABELS.get(m, m): v.get(m, "-") for m in methods}}
                         for k, v in rows.items()])


def calibration(table2_seeds: pd.DataFrame, reference: pd.DataFrame,
                orderings_table2: pd.DataFrame) -> pd.DataFrame:
    """Calibration against the paper's Table 2, per method of the paper.

    Returns
    -------
    DataFrame
        ``method, median_ours_px, median_paper_px, ratio, within_half_to_double``,
        and for AAM-TPS the rows where it is below LK (``aam_below_lk_rows``,
        ``aam_below_lk_significant``, out of ``n_rows``).
    """
    rows = []
    means = table2_seeds.pivot_table(index="combo", columns="method", values="mean")
    below = orderings_table2[(orderings_table2["lower"] == "aam_tps")
                             & (orderings_table2["higher"] == "lk")]
    for method, column in (("aam_tps", "aam_tps_px"), ("lk", "lk_px")):
        if method not in means:
            continue
        ours = float(np.nanmedian(means[method]))
        paper = float(reference[column].median())
        rows.append({"method": method, "median_ours_px": ours, "median_paper_px": paper,
                     "ratio": ours / paper, "within_half_to_double": 0.5 <= ours / paper <= 2.0,
                     "aam_below_lk_rows": int(len(below)),
                     "aam_below_lk_significant": int(below["significant"].sum()),
                     "n_rows": int(len(means))})
    return pd.DataFrame(rows)


def render_seeds_report(tables: Mapping[str, pd.DataFrame], *, stores: Sequence[str],
                        reference: pd.DataFrame, files: Sequence[str]) -> str:
    """The text of the multi-seed ``report.md`` (see ``evaluate_seeds``)."""
    from .tracking import TABLE2_METHODS
    t2 = tables["table2_seeds"]
    n_seeds = int(t2["n_seeds"].max()) if len(t2) else 0
    head = tables["headline_seeds"]
    wide_head = {m: _ci_wide(head[head["measure"] == m], "measure", TABLE2_METHODS,
                             1 if m.endswith("px_1024") else 3) for m in head["measure"].unique()}
    table2_wide = _ci_wide(t2, "combo", TABLE2_METHODS, 1).merge(
        reference.rename(columns={"sequence": "combo", "aam_tps_px": "AAM-TPS (paper)",
                                  "lk_px": "LK (paper)"}), on="combo", how="left")
    cal = calibration(t2, reference, tables["orderings_table2"])
    significant = tables["orderings_headline"]
    significant = significant[significant["significant"]]
    lines = [f"- {r.measure}: {LABELS.get(r.lower, r.lower)} < {LABELS.get(r.higher, r.higher)} "
             f"(by {r.mean_difference:.3g}, p = {r.p_value:.3g})"
             for r in significant.itertuples(index=False)]
    blocks = [
        f"# d3dfacs evaluation over {n_seeds} corpus seeds",
        "Stores: " + ", ".join(f"`{s}`" for s in stores) + ". Each seed's full report is in "
        "`seed_<k>/report.md`. Every figure is the mean over seeds with its 95% confidence "
        "interval (Student's t, n_seeds - 1 degrees of freedom); an ordering is significant "
        "when the paired t-test over seeds of the per-seed differences gives p < 0.05 "
        "(two-sided). " + REFERENCE_NOTE,
        "## Headline, mean [95% CI] over seeds",
        *[f"**{m}**\n\n" + markdown_table(t, 3) for m, t in wide_head.items()],
        "Significant orderings (paired t over seeds):\n\n" + ("\n".join(lines) or "(none)"),
        "## Table 2, mean [95% CI] over seeds (px @1024x1280; annotated frames excluded)",
        markdown_table(table2_wide, 1),
        "## Calibration against the paper's Table 2",
        "Median over the 8 rows of each method's mean error, against the paper's median; the "
        "target is a ratio within [0.5, 2], and AAM-TPS below LK on every row.",
        markdown_table(cal, 2),
        "## Difficulty of each row (mean over seeds)",
        DIFFICULTY_NOTE,
        markdown_table(tables["difficulty_seeds"], 3),
        "## Files", "\n".join(f"- `{name}`" for name in files)]
    return "\n\n".join(b.rstrip("\n") for b in blocks) + "\n"


SYNTHESIS_NOTE = (
    "For each AU combination coded at a peak frame, the model's AU-driven synthesis (shape "
    "and texture from the AU basis) against the sequences' registered peak frames (the "
    "Procrustes-aligned registered mesh of Steps 4-5 and the registered texture, covered "
    "pixels only; not the generator's canonical surface, which has no vertex "
    "correspondence with the model), beside the model's mean face. `mesh_error_mm`: mean "
    "per-vertex distance after a rigid alignment; `texture_rms_grey`: RMS over covered "
    "entries, 8-bit levels. Both are dominated by the subject's identity, which no AU code "
    "carries; `mesh_change_error_mm` and `texture_change_rms_grey` compare the "
    "peak-minus-neutral change instead (the mean face predicts none). In-sample when the "
    "model was trained on these sequences.")


def synthesis_section(store, model_name: "str | None", sequences: pd.DataFrame,
                      out_dir: "str | os.PathLike") -> str:
    """The report's "AU-driven synthesis" section (markdown, starting with a
    blank line), writing ``synthesis.csv``/``.parquet`` and ``synthesis.png``
    into ``out_dir``; a one-line note when there is no model with an AU basis.

    See :func:`d3dfacs.evaluation.synthesis.synthesis_scores`.
    """
    from ..errors import ParameterError
    from .synthesis import synthesis_figure, synthesis_scores

    title = "\n## AU-driven synthesis against the true peaks\n\n"
    if model_name is None:
        return title + "No model evaluated.\n"
    try:
        table, truths = synthesis_scores(store, model_name, sequences)
    except ParameterError as exc:
        return title + f"Not scored: {exc}.\n"
    if table.empty:
        return title + f"Model `{model_name}`: no peak frame with an AU combination it knows.\n"
    files = [os.path.basename(p) for p in write_table(table, out_dir, "synthesis").values()]
    figure = synthesis_figure(store, model_name, truths, Path(out_dir) / "synthesis.png")
    blocks = [f"Model `{model_name}`. " + SYNTHESIS_NOTE, markdown_table(table, 2)]
    if figure:
        blocks.append("Synthesised faces beside a true (registered) peak of the same "
                      "combination, rendered frontally with their textures, and the two UV "
                      "textures: ![synthesis](synthesis.png)")
    blocks.append("Files: " + ", ".join(f"`{name}`" for name in files + (
        ["synthesis.png"] if figure else [])))
    return title + "\n\n".join(blocks) + "\n"
