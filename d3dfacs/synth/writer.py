"""Write a whole synthetic corpus in the D3DFACS layout (see ``schemas/raw_corpus.md``)."""
from __future__ import annotations

import functools

import json
import os
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..runtime.outdir import check_out, staged_out
from ..runtime.parallel import FrameCost, choose_for_frames
from ..runtime.pool import run_tasks
from ..facs import parse_facs
from ..io.landmarks import write_pts
from .actions import INTENSITY_WEIGHT, check_codes
from .correspondence import anatomical_mm
from .face import LANDMARK_NAMES, make_subject
from .frame import render_frame, write_frame_files
from .presets import DEMOGRAPHICS, EXPERTS, Preset, get_preset
from .difficulty import Difficulty, get_difficulty
from .sequence import (SequencePlan, plan_performance, plan_sequence, rebase_session,
                       session_rotation)
from .naming import draw_codes, folder_numbers, frame_stem, sequence_seed, stable_key  # noqa: F401
from .texture import albedo_resolution_mm, make_albedo

#: Version of the raw-corpus layout written here (``schemas/raw_corpus.md``); 2:
#: ``.pts`` landmarks in the IBUG 1-based convention (version 1: 0-based).
RAW_CORPUS_VERSION = 2
#: Annotator noise of the manual landmarks at 1280 columns (px).
ANNOTATOR_NOISE_PX = 1.0


@dataclass
class CorpusManifest:
    """What :func:`generate_corpus` wrote.

    Attributes
    ----------
    root : Path
    preset : str
    seed : int
    format : str
        ``"obj"`` or ``"flame-ply"``.
    resolution : (rows, cols)
    sequences : pandas.DataFrame
        One row per sequence: ``subject, sequence, codes, first_frame,
        last_frame, n_frames, peak_frame, mean_vertices``.
    """

    root: Path
    preset: str
    seed: int
    format: str
    resolution: tuple[int, int]
    sequences: pd.DataFrame = field(repr=False)

    def __len__(self) -> int:
        return len(self.sequences)

    @property
    def n_frames(self) -> int:
        return int(self.sequences["n_frames"].sum())

    @property
    def subjects(self) -> list[str]:
        return sorted(self.sequences["subject"].unique())

    def disk_mb(self) -> float:
        """Size of everything under ``root`` in MB."""
        total = sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())
        return total / 1e6

    def summary(self) -> pd.DataFrame:
        """One-row table: subjects, sequences, frames, vertices/frame, MB on disk."""
        return pd.DataFrame([{
            "subjects": len(self.subjects), "sequences": len(self),
            "frames": self.n_frames,
            "vertices/frame": int(round(float(np.average(
                self.sequences["mean_vertices"], weights=self.sequences["n_frames"])))),
            "UV map": f"{self.resolution[0]}x{self.resolution[1]}" if self.format == "obj" else "-",
            "MB on disk": round(self.disk_mb(), 1)}])


def _resolve_plan(preset: Preset, seed: int, subjects, sequences) -> list[tuple[str, str, str | None]]:
    if preset.sequences is None:
        from .design import paper_design
        table = paper_design(seed)
        plan = list(zip(table["subject"], table["sequence"], table["codes"]))
    else:
        plan = list(preset.sequences)
    order = list(dict.fromkeys(s for s, _, _ in plan))
    if subjects is not None:
        if isinstance(subjects, (int, np.integer)):
            if subjects < 1:
                raise ParameterError("synth: subjects must be at least 1")
            chosen = order[:int(subjects)] if subjects <= len(order) else (
                order + [f"Subject{i:02d}" for i in range(len(order) + 1, int(subjects) + 1)])
        else:
            chosen = [str(s).strip() for s in subjects if str(s).strip()]
            if not chosen:
                raise ParameterError("synth: empty subject list")
        by_subject = {s: [(f, c) for t, f, c in plan if t == s] for s in order}
        plan = []
        for i, name in enumerate(chosen):
            template = by_subject.get(name, by_subject[order[i % len(order)]])
            plan += [(name, f, c) for f, c in template]
    if sequences is not None:
        if isinstance(sequences, (int, np.integer)):
            if sequences < 1:
                raise ParameterError("synth: sequences must be at least 1")
            # an evenly spread subset, so a cut-down paper corpus still mixes
            # single codes and combinations
            kept = []
            for name in dict.fromkeys(s for s, _, _ in plan):
                own = [row for row in plan if row[0] == name]
                if len(own) > sequences:
                    picks = np.unique(np.round(np.linspace(0, len(own) - 1, int(sequences))))
                    own = [own[int(i)] for i in picks]
                kept += own
            plan = kept
        else:
            names = list(dict.fromkeys(s for s, _, _ in plan))
            specs = []
            for text in sequences:
                text = str(text).strip()
                numbers = folder_numbers(text)
                folder = "+".join(str(n) for n in numbers)
                decorated = any(not tok.strip().isdigit() for tok in text.split("+"))
                specs.append((folder, parse_facs(text).canonical if decorated else None))
            plan = [(s, f, c) for s in names for f, c in specs]
    seen = set()
    for s, f, _ in plan:
        if (s, f) in seen:
            raise ParameterError(f"synth: sequence {f!r} appears twice for subject {s!r}")
        seen.add((s, f))
    return plan


def subject_table(subjects: Iterable[str]) -> pd.DataFrame:
    """``subject, facs_expert, sex, age`` for the given subjects."""
    with resources.files("d3dfacs.catalog").joinpath("d3dfacs_subjects.csv").open() as f:
        catalog = pd.read_csv(f)
    experts = set(catalog.loc[catalog["facs_expert"].astype(str).str.lower() == "true",
                              "subject"]) or set(EXPERTS)
    rows = []
    for name in subjects:
        sex, age = DEMOGRAPHICS.get(name, ("F" if stable_key(name) % 2 else "M",
                                           23 + stable_key(name) % 19))
        rows.append({"subject": name, "facs_expert": "true" if name in experts else "false",
                     "sex": sex, "age": age})
    return pd.DataFrame(rows, columns=["subject", "facs_expert", "sex", "age"])


def plan_for(seed: int, subject: str, folder: str, codes: str | None, preset: Preset,
             n_frames: int | None, difficulty: Difficulty | None = None
             ) -> tuple[str, SequencePlan, dict[int, str]]:
    """The peak codes, time course and laterality of one sequence."""
    rng = np.random.default_rng(sequence_seed(seed, subject, folder))
    peak_codes = draw_codes(folder, rng) if codes is None else parse_facs(codes).canonical
    combo = parse_facs(peak_codes)
    if sorted(set(folder_numbers(folder))) != list(combo.numbers):
        raise ParameterError(f"synth: codes {peak_codes!r} do not match folder {folder!r}")
    check_codes(combo.numbers)
    if n_frames is None:
        jitter = preset.frame_jitter
        n = preset.n_frames + (int(rng.integers(-jitter, jitter + 1)) if jitter else 0)
    else:
        n = int(n_frames)
    if n < 3:
        raise ParameterError(f"synth: a sequence needs at least 3 frames, not {n}")
    codes_t = tuple(c.code for c in combo)
    apex = [INTENSITY_WEIGHT[c.intensity] for c in combo]
    if difficulty is None or difficulty.is_easy:
        plan = plan_sequence(rng, codes_t, apex, n)
    else:
        plan = plan_performance(rng, codes_t, apex, n, difficulty)
    laterality = {c.code: c.laterality for c in combo if c.laterality}
    return peak_codes, plan, laterality


def _angle(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"synth: session_pose_deg must be a number of degrees, "
                             f"not {value!r}") from None


def with_session_poses(jobs: list, seed: int, angle_deg: float) -> list:
    """Jobs whose sequences after each subject's first are turned by ``angle_deg``.

    ``jobs`` are ``(subject, folder, codes, plan, laterality)``. A subject's
    first sequence is its first by folder name (as Step 3 picks a subject's
    own template, :func:`d3dfacs.registration.template.subject_template`):
    it keeps its head motion and its first frame's pose is the base of the
    others (:func:`~.sequence.rebase_session`); each other sequence's
    rotation axis comes from its own seeded stream.
    """
    first = {}
    for subject, folder, _, plan_s, _ in sorted(jobs, key=lambda job: (job[0], job[1])):
        first.setdefault(subject, (folder, plan_s.head_pose[0]))
    out = []
    for subject, folder, codes, plan_s, laterality in jobs:
        if folder != first[subject][0]:
            base = first[subject][1]
            rng = np.random.default_rng(sequence_seed(seed, subject, folder, 7000))
            pose = rebase_session(plan_s.head_pose, base, session_rotation(rng, angle_deg))
            plan_s = replace(plan_s, head_pose=pose)
        out.append((subject, folder, codes, plan_s, laterality))
    return out


def _check_overrides(n_frames, n_vertices, resolution):
    if n_vertices is not None and int(n_vertices) < 200:
        raise ParameterError(f"synth: n_vertices must be at least 200, not {n_vertices}")
    if resolution is not None:
        if len(resolution) != 2 or min(int(resolution[0]), int(resolution[1])) < 16:
            raise ParameterError(f"synth: resolution must be (rows, cols) >= 16, not {resolution}")
    if n_frames is not None and int(n_frames) > 999:
        raise ParameterError("synth: at most 999 frames per sequence (3-digit frame numbers)")


def generate_corpus(out_dir: str | os.PathLike, preset: "str | Preset" = "tiny", seed: int = 0, *,
                    subjects: "int | Sequence[str] | None" = None,
                    sequences: "int | Sequence[str] | None" = None,
                    n_frames: int | None = None, n_vertices: int | None = None,
                    resolution: tuple[int, int] | None = None, progress: bool = True,
                    with_groundtruth: bool = True, format: str = "obj",
                    workers: int | None = 1, difficulty: "str | Difficulty" = "easy",
                    session_pose_deg: float | None = None,
                    overwrite: bool = False) -> CorpusManifest:
    """Write a synthetic D3DFACS-format corpus.

    Parameters
    ----------
    out_dir : path-like
        The corpus root (its parent folders are created): new, empty or,
        with ``overwrite``, an earlier d3dfacs output (a corpus this
        function wrote), replaced only once the new corpus is complete. Written all-or-nothing
        (:func:`d3dfacs.runtime.outdir.staged_out`): a failure leaves it as it was.
    preset : str or Preset
        ``"tiny"``, ``"small"``, ``"table2"`` or ``"paper"`` (see
        :data:`d3dfacs.synth.PRESETS`).
    seed : int
        Same preset + seed + overrides give byte-identical files.
    subjects : int or list of str, optional
        The first N subjects of the preset, or these names (a name the
        preset lacks performs the sequences of the preset subject in its
        position).
    sequences : int or list of str, optional
        At most N sequences per subject, or these combos (FACS strings, the
        folder name keeps their order) for every subject.
    n_frames : int, optional
        Frames per sequence.
    n_vertices : int, optional
        Approximate vertices per mesh.
    resolution : (rows, cols), optional
        UV map size.
    progress : bool
        Show a tqdm progress bar.
    with_groundtruth : bool
        Also write ``groundtruth/`` (canonical coordinates, landmarks, pose,
        activations).
    format : {"obj", "flame-ply"}
        Raw 3dMD-style OBJ+BMP, or the FLAME-registered PLY release layout.
    workers : int or None
        Processes writing sequences in parallel (the files are the same
        whatever the number); ``None`` runs in process when the corpus is
        too small to repay starting a pool, else on 2 (:mod:`d3dfacs.runtime.parallel`).
    difficulty : {"easy", "paper", "hard"} or Difficulty
        Which physical mechanisms of real captures the corpus has
        (:mod:`d3dfacs.synth.difficulty`, ``schemas/raw_corpus.md``):
        ``easy`` (default) is the fast corpus of the unit tests, ``paper``
        is calibrated to the real captures, ``hard`` exaggerates them.
    session_pose_deg : float, optional
        Overrides the difficulty's ``session_pose_deg``: each of a
        subject's sequences after its first starts turned by exactly this
        angle (degrees, about the neck, mostly yaw) against the first one's
        first frame (:mod:`d3dfacs.synth.sequence`).
    overwrite : bool
        Replace an earlier corpus at ``out_dir``.

    Returns
    -------
    CorpusManifest
    """
    if format not in ("obj", "flame-ply"):
        raise ParameterError(f"synth: format must be 'obj' or 'flame-ply', not {format!r}")
    _check_overrides(n_frames, n_vertices, resolution)
    level = get_difficulty(difficulty)
    if session_pose_deg is not None:
        level = replace(level, session_pose_deg=_angle(session_pose_deg))
    spec = get_preset(preset)
    seed = int(seed)
    plan = _resolve_plan(spec, seed, subjects, sequences)
    res = tuple(int(v) for v in (resolution or spec.resolution))
    n_vert = int(n_vertices or spec.n_vertices)
    # A corpus root's parents are made, as before (run_demo and the benchmarks
    # pass OUT/seed0/raw); the root itself is written all-or-nothing.
    Path(out_dir).absolute().parent.mkdir(parents=True, exist_ok=True)
    root = check_out(out_dir, overwrite=overwrite, option="synth OUT")
    jobs = [(s, f) + plan_for(seed, s, f, c, spec, n_frames, level) for s, f, c in plan]
    if level.session_pose_deg is not None:
        jobs = with_session_poses(jobs, seed, level.session_pose_deg)
    overrides = dict(subjects=subjects if subjects is None or isinstance(
                         subjects, (int, np.integer)) else list(subjects),
                     sequences=sequences if sequences is None or isinstance(
                         sequences, (int, np.integer)) else list(sequences),
                     n_frames=n_frames, n_vertices=n_vertices,
                     resolution=None if resolution is None else list(res))
    with staged_out(root, overwrite=overwrite, option="synth OUT") as work:
        tasks = [(str(work), seed, s, f, plan_s, laterality, n_vert, res, with_groundtruth,
                  format, level) for s, f, _, plan_s, laterality in jobs]
        table = _write_sequences(jobs, tasks, workers, f"synth {spec.name}", progress)
        coding = table[["subject", "sequence", "peak_frame", "codes"]].sort_values(
            ["subject", "sequence"], kind="stable")
        coding.to_csv(work / "facs_coding.csv", index=False, lineterminator="\n")
        subject_table(list(dict.fromkeys(table["subject"]))).sort_values("subject").to_csv(
            work / "subjects.csv", index=False, lineterminator="\n")
        if with_groundtruth:
            _write_groundtruth_manifest(work, spec, seed, res, n_vert, format, level, overrides)
    return CorpusManifest(root, spec.name, seed, format, res, table)


def _write_sequences(jobs, tasks, workers, label: str, progress: bool) -> pd.DataFrame:
    """Write every sequence (:func:`_run_sequences`); one summary row each."""
    from ..runtime.progress import progress_bar
    total = sum(len(p.frames) for _, _, _, p, _ in jobs)
    bar = progress_bar(label, total=total, unit="frame", enabled=progress)
    rows = []
    try:
        for (subject, folder, peak_codes, plan_s, _), mean_v in zip(
                jobs, _run_sequences(tasks, workers, bar)):
            rows.append({"subject": subject, "sequence": folder, "codes": peak_codes,
                         "first_frame": int(plan_s.frames[0]), "last_frame": int(plan_s.frames[-1]),
                         "n_frames": len(plan_s.frames), "peak_frame": plan_s.peak_frame,
                         "mean_vertices": mean_v})
    finally:
        bar.close()
    return pd.DataFrame(rows)


@functools.lru_cache(maxsize=16)
def _subject(name: str, seed: int):
    return make_subject(name, seed)


def _sequence_task(task) -> float:
    """Write one sequence (in a worker process or this one); its mean vertex count."""
    root, seed, subject, folder, plan_s, laterality, n_vert, res, with_gt, format, level = task
    shape = _subject(subject, seed)
    if format == "obj":
        return _write_obj_sequence(Path(root), shape, seed, subject, folder, plan_s, laterality,
                                   n_vert, res, with_gt, level)
    from .flame import write_flame_sequence
    return write_flame_sequence(Path(root), shape, seed, subject, folder, plan_s, laterality,
                                with_gt)


#: Measured in-process seconds to render and write one frame: a fixed part
#: plus a part per UV megapixel (0.9 s for a 1024x1280, 30K-vertex frame).
_FRAME_COST = FrameCost(fixed_s=0.05, per_unit_s=0.65)


def _run_sequences(tasks, workers: int | None, bar):
    """Mean vertex counts in task order; sequences are independent (each seeds
    its own generator), so processes give byte-identical files."""
    rows, cols = tasks[0][7] if tasks else (0, 0)
    choice = choose_for_frames([len(task[4].frames) for task in tasks], rows * cols / 1e6,
                               _FRAME_COST, workers)
    for task, mean_v in zip(tasks, run_tasks(_sequence_task, tasks, choice, ordered=True)):
        bar.update(len(task[4].frames))
        yield mean_v


def _write_obj_sequence(root: Path, shape, seed, subject, folder, plan: SequencePlan, laterality,
                        n_vertices, resolution, with_groundtruth, level=None) -> float:
    seq_dir = root / subject / folder
    seq_dir.mkdir(parents=True, exist_ok=True)
    gt_dir = root / "groundtruth" / subject / folder
    ann_dir = root / "annotations" / subject / folder
    if with_groundtruth:
        gt_dir.mkdir(parents=True, exist_ok=True)
    ann_dir.mkdir(parents=True, exist_ok=True)
    albedo = make_albedo(shape, albedo_resolution_mm(resolution), seed)
    annotated = set(plan.annotated_frames())
    physics = {} if level is None or level.is_easy else {"difficulty": level}
    n_vertices_written = []
    for i, number in enumerate(plan.frames):
        rng = np.random.default_rng(sequence_seed(seed, subject, folder, 1000 + i))
        weights = plan.weights_at(i)
        frame = render_frame(shape, weights, laterality=laterality, head_pose=plan.head_pose[i],
                             n_vertices=n_vertices, resolution=resolution,
                             light_dir=plan.light_dir[i], gain=float(plan.light_gain[i]),
                             rng=rng, albedo=albedo, blink=plan.blink_at(i), **physics)
        stem = frame_stem(folder, number)
        write_frame_files(frame, seq_dir / f"{stem}.obj", seq_dir / f"{stem}.bmp",
                          gt_dir / f"{stem}.npz" if with_groundtruth else None,
                          frame_number=int(number), extra={"anatomical_mm": anatomical_mm(
                              shape, frame.scan.params).astype(np.float32)},
                          header=f"d3dfacs synthetic scan\nsubject {subject} sequence {folder} "
                                 f"frame {int(number):03d}")
        n_vertices_written.append(len(frame.scan.vertices_mm))
        if i in annotated:
            noise_rng = np.random.default_rng(sequence_seed(seed, subject, folder, 5000 + i))
            sigma = ANNOTATOR_NOISE_PX * resolution[1] / 1280.0
            write_pts(ann_dir / f"{stem}.pts",
                      frame.landmarks_px + noise_rng.normal(0.0, sigma, frame.landmarks_px.shape))
    return float(np.mean(n_vertices_written))


def _write_groundtruth_manifest(root: Path, spec: Preset, seed, resolution, n_vertices, format,
                                level: Difficulty, overrides) -> None:
    from .actions import INTERACTIONS, SUPPORTED_CODES
    gt = root / "groundtruth"
    gt.mkdir(parents=True, exist_ok=True)
    manifest = {
        "format_version": RAW_CORPUS_VERSION,
        "generator": "d3dfacs.synth",
        "preset": spec.name, "seed": seed, "overrides": overrides, "format": format,
        "resolution": list(resolution), "n_vertices_target": n_vertices,
        "units": {"canonical_mm": "mm", "landmarks_mm": "mm", "landmarks_px": "px (x=col, y=row)",
                  "head_pose": "4x4 rigid, mm, x' = R x + t", "canonical_param": "(a_mm, h_mm)",
                  "ply_vertices": "m"},
        "canonical_param": "a_mm = 80 mm * cylinder angle about the head axis (positive to the "
                           "subject's left), h_mm = height on the neutral face",
        "landmark_names": list(LANDMARK_NAMES),
        "supported_codes": list(SUPPORTED_CODES),
        "interactions": ["+".join(map(str, k)) for k in INTERACTIONS],
        "annotator_noise_px_at_1280": ANNOTATOR_NOISE_PX,
        "difficulty": level.name,
        "difficulty_params": level.as_dict(),
    }
    (gt / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
