"""Step 3 against the relative head pose between sessions: a dose-response table.

For each difficulty (``paper``, ``hard``), corpus seed and relative session
pose (0, 5, 10, 20 degrees: ``d3dfacs synth --session-pose-deg``, the
subject's second sequence turned by exactly that angle about the neck,
mostly yaw, against its first), synthesises a small corpus (1 subject x 2
sequences x 3 frames, tiny preset at 256x320), ingests it with ground
truth, runs ``rasterise``, ``lk`` (Step 2; the neutral frames scored do not
depend on it) and ``register_global`` once per ``refine`` (``rigid3d`` when
this checkout has it, ``dense``, ``none``), and scores Step 3 at the
neutral frame of the non-template sequence against ground truth
(:func:`d3dfacs.evaluation.groundtruth_steps.groundtruth_steps`; within
subject the truth is exact). Prints and writes (``docs/results/
bench_step3_pose.md`` and ``.json``) the mean over seeds with the 95% t
interval (:func:`d3dfacs.evaluation.seeds.mean_ci`), inside and outside the
template's landmark hull.

    nice -n 10 .venv/bin/python benchmarks/bench_step3_pose.py --seeds 0 1 2 3 4 \\
        --work /tmp/bsp-run

(about 5 min wall, 2.3 min CPU on the 2-core machine, 40 corpora x 3 refines).
The JSON also holds the per-region rows (brows, eyes, nose, mouth, cheeks,
jaw; :func:`~d3dfacs.evaluation.groundtruth_steps.feature_regions`) and the
seconds each ``register_global`` took.
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from d3dfacs.evaluation.groundtruth_steps import groundtruth_steps
from d3dfacs.evaluation.seeds import mean_ci
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.synth import generate_corpus
from d3dfacs.transforms import run
from d3dfacs.transforms.register_global import TRANSFORM as REGISTER_GLOBAL

ROOT = Path(__file__).resolve().parent.parent
NAME = "bench_step3_pose"
ANGLES = (0.0, 5.0, 10.0, 20.0)
REFINES = ("rigid3d", "dense", "none")
CORPUS = dict(preset="tiny", subjects=1, sequences=2, n_frames=3, resolution=(256, 320))


def available_refines() -> list[str]:
    """The ``refine`` values of this checkout's Step 3, in :data:`REFINES` order."""
    param = next(p for p in REGISTER_GLOBAL.params if p.name == "refine")
    return [r for r in REFINES if r in param.choices]


def one_corpus(work: Path, difficulty: str, seed: int, angle: float,
               refines: list[str]) -> list[dict]:
    """Step 3 neutral-frame errors of one corpus, one row per (refine, region)."""
    folder = work / f"{difficulty}-seed{seed}-pose{angle:g}"
    shutil.rmtree(folder, ignore_errors=True)
    raw, url = folder / "raw", folder / "store"
    generate_corpus(raw, seed=seed, difficulty=difficulty, session_pose_deg=angle,
                    progress=False, **CORPUS)
    ingest(raw, url, with_groundtruth=True, progress=False)
    store = Store.open(url, mode="r+")
    for step in ("rasterise", "lk"):
        _run(store, step, {}, folder)
    rows = []
    for refine in refines:
        start = time.perf_counter()
        _run(store, "register_global", {"method": "lk", "refine": refine}, folder)
        seconds = time.perf_counter() - start
        result = groundtruth_steps(store.refresh(), store.table("sequences"), "lk",
                                   frame_step=1000)
        s3 = result.tables["step3"]
        s3 = s3[(s3["relation"] == "within") & s3["is_neutral"]]
        for region, part in s3.groupby("region"):
            n = part["n_pixels"].to_numpy(np.float64)
            rows.append({"difficulty": difficulty, "seed": seed, "pose_deg": angle,
                         "refine": refine, "region": region,
                         "mean_mm": float(np.sum(part["mean_mm"] * n) / max(n.sum(), 1.0)),
                         "n_pixels": int(n.sum()), "step3_s": round(seconds, 2)})
    shutil.rmtree(folder, ignore_errors=True)
    return rows


def _run(store, step: str, params: dict, folder: Path) -> None:
    report = run(store, step, params=params, progress=False, executor="serial")
    if report.failed:
        raise SystemExit(f"{folder}: {step} {params} failed: {report.failed}")


def summarise(values: pd.DataFrame) -> pd.DataFrame:
    """``difficulty, refine, region, pose_deg, n_seeds, mean, ci_low, ci_high``."""
    rows = []
    for key, part in values.groupby(["difficulty", "refine", "region", "pose_deg"], sort=False):
        mean, low, high = mean_ci(part["mean_mm"])
        rows.append({**dict(zip(["difficulty", "refine", "region", "pose_deg"], key)),
                     "n_seeds": int(part["mean_mm"].notna().sum()), "mean": mean,
                     "ci_low": low, "ci_high": high})
    return pd.DataFrame(rows)


def markdown(summary: pd.DataFrame, regions=("inside", "outside")) -> str:
    """One table: a row per (difficulty, refine, region), a column per pose."""
    angles = sorted(summary["pose_deg"].unique())
    lines = ["| difficulty | refine | region | " + " | ".join(f"{a:g} deg" for a in angles)
             + " |", "|---|---|---|" + "---|" * len(angles)]
    for (difficulty, refine, region), part in summary.groupby(
            ["difficulty", "refine", "region"], sort=False):
        if region not in regions:
            continue
        by = part.set_index("pose_deg")
        cells = [f"{by.at[a, 'mean']:.2f} [{by.at[a, 'ci_low']:.2f}, {by.at[a, 'ci_high']:.2f}]"
                 if a in by.index else "-" for a in angles]
        lines.append(f"| {difficulty} | {refine} | {region} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_result(results_dir: Path, command: str, values: pd.DataFrame, summary: pd.DataFrame,
                 meta: dict) -> None:
    """``NAME.json`` (rows, command, commit, machine) and ``NAME.md`` (header + table)."""
    results_dir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    record = {"name": NAME, "command": command, "date": stamp, "commit": _commit(),
              "machine": {"python": platform.python_version(), "platform": platform.platform()},
              "meta": meta, "summary": json.loads(summary.to_json(orient="records")),
              "rows": json.loads(values.to_json(orient="records"))}
    (results_dir / f"{NAME}.json").write_text(json.dumps(record, indent=1) + "\n")
    header = (f"`{command}` — {stamp}, commit {record['commit']}; Step 3 within-subject "
              f"error (mm) at the neutral frame, mean [95% CI] over {meta['n_seeds']} seeds, "
              f"by relative session pose; refine values: {', '.join(meta['refines'])}.")
    notes = "".join(f"\n- {n}" for n in meta["notes"])
    (results_dir / f"{NAME}.md").write_text(f"{header}\n\n{markdown(summary)}\n{notes}\n")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--difficulty", nargs="+", default=["paper", "hard"])
    parser.add_argument("--poses", type=float, nargs="+", default=list(ANGLES))
    parser.add_argument("--work", default="/tmp/bench-step3-pose",
                        help="scratch folder for the corpora and stores (emptied per corpus)")
    parser.add_argument("--results-dir", default=str(ROOT / "docs" / "results"))
    args = parser.parse_args(argv)
    refines = available_refines()
    notes = [] if "rigid3d" in refines else [
        "refine=rigid3d is not in this checkout's register_global: run with dense/none only."]
    start = time.perf_counter()
    rows = []
    for difficulty in args.difficulty:
        for seed in args.seeds:
            for angle in args.poses:
                rows += one_corpus(Path(args.work), difficulty, seed, angle, refines)
                print(f"{difficulty} seed {seed} pose {angle:g}: "
                      f"{time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    values = pd.DataFrame(rows)
    summary = summarise(values)
    wall = time.perf_counter() - start
    command = shlex.join(["python", "benchmarks/bench_step3_pose.py", *(
        a for a in (sys.argv[1:] if argv is None else argv))])
    meta = {"n_seeds": len(args.seeds), "seeds": args.seeds, "difficulties": args.difficulty,
            "poses_deg": args.poses, "refines": refines, "corpus": {
                **CORPUS, "resolution": list(CORPUS["resolution"])},
            "step2_method": "lk", "wall_s": round(wall, 1), "notes": notes}
    write_result(Path(args.results_dir), command, values, summary, meta)
    print(markdown(summary))
    for n in notes:
        print(f"- {n}")
    print(f"({wall:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
