"""The whole pipeline at paper size: core-seconds and stored MB per frame, per
step, beside the same figures for a previous store layout measured in the
same run (issue 15).

What it does
------------
1. Writes a synthetic paper-size corpus once (``d3dfacs synth --preset
   table2``: 1024x1280 UV maps, ~30K vertices; ``--sequences`` x
   ``--frames``), with the current checkout, and a tiny warm-up corpus.
2. For each layout -- this checkout ("new") and ``--baseline-ref`` ("old",
   by default ``b7216d3``, main before issue 15, checked out with ``git
   worktree add`` into a temporary folder) -- runs a driver in a fresh
   interpreter that imports that layout's ``d3dfacs`` (``PYTHONPATH``
   first; the installed third-party packages are shared, so nothing is
   pip-installed). The driver runs the whole chain once on the warm-up
   corpus (imports and numba compiles, untimed), then on the paper-size
   corpus, every step in process exactly as ``d3dfacs ingest RAW STORE
   --workers 1`` / ``d3dfacs run STORE STEP --serial``:
   ingest, rasterise, the five Step-2 methods (``d3dfacs.names``),
   register_global, sample_meshes, procrustes, build_model (default method),
   then Steps 3-6 again on aam_tps (the chain issue 15 states its target
   for; that second chain is not counted in "whole store").
3. Per step it records process CPU time (``resource.getrusage`` of self +
   children, user + system) around the step, and the bytes its arrays take
   in the store (the files under each catalogued ``array_path`` of that
   step); then the whole store's bytes, and the peak RSS (the child's own
   ``VmHWM``; ``ru_maxrss`` would count the parent's pages shared until
   exec) of ``d3dfacs run STORE aam_tps --serial --force`` as a subprocess.
4. Prints per step core-s/frame and MB/frame for new and old and their
   ratio new/old, the raw files' MB/frame, the store's MB/frame; writes the
   same as CSV (``--csv``); ``--markdown`` also prints the README's
   "Scaling out" table from the new layout's figures.

Works on both layouts: it only uses the CLI, the catalogue's ``derived``
table (``step``, ``array_path``) and file sizes.

Commands
--------
Paper size, 2 sequences x 4 frames, against main before issue 15 (about
15-25 minutes on 2 loaded cores)::

    nice -n 10 .venv/bin/python benchmarks/bench_pipeline.py --csv bench_pipeline.csv --markdown

Quick check of the script itself (small frames, no baseline)::

    .venv/bin/python benchmarks/bench_pipeline.py --resolution 256x320 --vertices 4000 \
        --frames 3 --no-baseline
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import add_result_arguments, command_line, markdown_table, result_name, write_result


REPO = Path(__file__).resolve().parents[1]
FULL_CORPUS_FRAMES = 47_000   # 519 sequences x ~90 frames
TABLE2_SUBJECT_SEQUENCES = 8  # sequences per subject in the table2 preset
SECOND_CHAIN_METHOD = "aam_tps"  # the chain issue 15 states its 0.6 core-s target for


# ---------------------------------------------------------------------------
# the driver: runs inside one layout's interpreter
# ---------------------------------------------------------------------------

def _cpu_s() -> float:
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def _chain():
    """(label, argv after STORE or None for ingest, catalogued steps) of the chain."""
    from d3dfacs import names
    method = names.DEFAULT_METHOD
    chain = [("ingest", None, [names.RAW]), (names.RASTERISE, [names.RASTERISE], [names.RASTERISE])]
    chain += [(m, [m], [m]) for m in names.STEP2_METHODS]
    chain += [(names.REGISTER_GLOBAL, [names.REGISTER_GLOBAL], [names.global_step(method)]),
              (names.SAMPLE_MESHES, [names.SAMPLE_MESHES], [names.meshes_step(method)]),
              (names.PROCRUSTES, [names.PROCRUSTES], [names.procrustes_step(method)]),
              (names.BUILD_MODEL, [names.BUILD_MODEL], [names.model_step("default")])]
    # The chain: Steps 3-6 again on aam_tps (a second chain in the
    # store, left out of "whole store").
    other = SECOND_CHAIN_METHOD
    param = ["--param", f"method={other}"]
    chain += [(f"{names.REGISTER_GLOBAL} ({other})", [names.REGISTER_GLOBAL, *param],
               [names.global_step(other)]),
              (f"{names.SAMPLE_MESHES} ({other})", [names.SAMPLE_MESHES, *param],
               [names.meshes_step(other)]),
              (f"{names.PROCRUSTES} ({other})", [names.PROCRUSTES, *param],
               [names.procrustes_step(other)]),
              (f"{names.BUILD_MODEL} ({other})",
               [names.BUILD_MODEL, *param, "--param", f"name={other}"], [names.model_step(other)])]
    return chain


def _tree_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _array_dir(store_dir: Path, prefix: str) -> Path | None:
    for candidate in (store_dir / "zarr" / prefix, store_dir / prefix):
        if candidate.exists():
            return candidate
    return None


def _step_bytes(store_dir: Path, steps: list[str]) -> int:
    import d3dfacs
    from d3dfacs import names
    store = d3dfacs.open_store(str(store_dir))
    prefixes = []
    if names.RAW in steps:
        prefixes += store.table("sequences")["array_prefix"].tolist()
    derived = store.table("derived")
    prefixes += derived.loc[derived["step"].isin(steps), "array_path"].tolist()
    total = 0
    for prefix in set(prefixes):
        folder = _array_dir(store_dir, str(prefix))
        total += _tree_bytes(folder) if folder is not None else 0
    return total


def _run_chain(raw: Path, store_dir: Path, timed: bool) -> list[dict]:
    from d3dfacs.cli import main
    rows = []
    for label, argv, steps in _chain():
        if argv is None:
            command = ["ingest", str(raw), str(store_dir), "--workers", "1", "--quiet"]
        else:
            command = ["run", str(store_dir), *argv, "--serial", "--quiet"]
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        rc = main(command)
        cpu1, wall1 = _cpu_s(), time.perf_counter()
        row = {"step": label, "rc": rc, "core_s": cpu1 - cpu0, "wall_s": wall1 - wall0}
        if timed:
            row["stored_bytes"] = _step_bytes(store_dir, steps)
        rows.append(row)
        print(f"  {label}: rc {rc}, {row['core_s']:.1f} core-s", file=sys.stderr, flush=True)
    return rows


_PEAK_CHILD = """
import sys
from d3dfacs.cli import main
rc = main(["run", sys.argv[1], sys.argv[2], "--serial", "--force", "--quiet"])
# VmHWM: this process's own peak RSS. ru_maxrss would also count the
# spawning parent's resident pages (shared with the child until exec).
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(f"VmHWM_kB {hwm}", file=sys.stderr)
sys.exit(rc)
"""


def _peak_rss(store_dir: Path, step: str) -> dict:
    """``d3dfacs run STORE step --serial --force`` in a fresh interpreter:
    its own peak RSS (``VmHWM``, Linux) and core-seconds."""
    process = subprocess.Popen([sys.executable, "-c", _PEAK_CHILD, str(store_dir), step],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    lines = [l for l in process.stderr.read().splitlines() if l.startswith("VmHWM_kB ")]
    return {"rc": process.returncode,
            "peak_rss_mb": int(lines[-1].split()[1]) / 1024.0 if lines else None,
            "core_s": usage.ru_utime + usage.ru_stime}


def driver(args) -> int:
    import d3dfacs
    from d3dfacs import names
    work = Path(args.work)
    print(f"driver: d3dfacs from {Path(d3dfacs.__file__).parent}", file=sys.stderr)
    store_dir = work / "store"
    for folder in (work / "warm-store", store_dir):  # a reused --workdir starts afresh
        shutil.rmtree(folder, ignore_errors=True)
    _run_chain(Path(args.warm), work / "warm-store", timed=False)
    steps = _run_chain(Path(args.raw), store_dir, timed=True)
    store = d3dfacs.open_store(str(store_dir))
    second = sum(s.get("stored_bytes", 0) for s in steps if s["step"].endswith(
        f"({SECOND_CHAIN_METHOD})"))
    result = {"d3dfacs": str(Path(d3dfacs.__file__).parent),
              "frames": int(store.table("sequences")["n_frames"].sum()),
              "store_bytes": _tree_bytes(store_dir) - second, "steps": steps,
              "peak": {"step": "aam_tps", **_peak_rss(store_dir, "aam_tps")}}
    assert "aam_tps" in names.STEP2_METHODS
    Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


# ---------------------------------------------------------------------------
# the orchestrator
# ---------------------------------------------------------------------------

def _synth(out: Path, args_list: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-m", "d3dfacs", "synth", str(out), *args_list,
                    "--workers", "1", "--quiet", "--no-groundtruth"], check=True, env=env,
                   stdout=subprocess.DEVNULL)


def _raw_bytes(raw: Path) -> int:
    return sum(p.stat().st_size for p in raw.rglob("*")
               if p.suffix.lower() in (".obj", ".bmp", ".ply"))


def _baseline_checkout(ref: str, where: Path) -> Path:
    checkout = where / "baseline"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--force",
                    str(checkout), ref], check=True, stdout=subprocess.DEVNULL)
    return checkout


def _remove_checkout(checkout: Path) -> None:
    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(checkout)],
                   check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _measure(layout: str, source: Path, raw: Path, warm: Path, work: Path) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    out = work / "result.json"
    env = {**os.environ, "PYTHONPATH": str(source)}
    if layout == "old":  # its own numba cache folder: the layouts' kernels never mix
        env["NUMBA_CACHE_DIR"] = env["D3DFACS_NUMBA_CACHE_DIR"] = str(work / "numba-cache")
    print(f"{layout}: running the chain with d3dfacs from {source}", file=sys.stderr, flush=True)
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--driver",
                    "--raw", str(raw), "--warm", str(warm), "--work", str(work),
                    "--out", str(out)], check=True, env=env, cwd=str(work))
    result = json.loads(out.read_text())
    expected = source.resolve() / "d3dfacs"
    if Path(result["d3dfacs"]).resolve() != expected:
        raise SystemExit(f"bench_pipeline: the {layout} driver imported d3dfacs from "
                         f"{result['d3dfacs']}, not {expected}")
    return result


def _ratio(new, old):
    return new / old if new is not None and old else None


def _table(new: dict, old: dict | None, raw_mb_frame: float) -> list[dict]:
    frames = new["frames"]
    old_steps = {s["step"]: s for s in old["steps"]} if old else {}
    rows = [{"step": "raw OBJ+BMP files", "core_s_per_frame_new": None,
             "mb_per_frame_new": raw_mb_frame, "mb_per_frame_old": raw_mb_frame if old else None}]
    for step in new["steps"]:
        before = old_steps.get(step["step"])
        row = {"step": step["step"], "ok_new": step["rc"] == 0,
               "core_s_per_frame_new": step["core_s"] / frames,
               "mb_per_frame_new": step["stored_bytes"] / 1e6 / frames}
        if before is not None:
            row.update(ok_old=before["rc"] == 0,
                       core_s_per_frame_old=before["core_s"] / old["frames"],
                       mb_per_frame_old=before["stored_bytes"] / 1e6 / old["frames"])
        rows.append(row)
    for label, members in _ONE_CHAIN.items():
        chain = [r for r in rows[1:] if r["step"] in members]
        total = {"step": label,
                 "core_s_per_frame_new": sum(r["core_s_per_frame_new"] for r in chain)}
        if old:
            total["core_s_per_frame_old"] = sum(r.get("core_s_per_frame_old") or 0 for r in chain)
        rows.append(total)
    rows.append({"step": "whole store (raw, rasterise, 5 methods, one chain)",
                 "mb_per_frame_new": new["store_bytes"] / 1e6 / frames,
                 "mb_per_frame_old": old["store_bytes"] / 1e6 / old["frames"] if old else None})
    rows.append({"step": "peak RSS MB, run aam_tps --serial",
                 "peak_rss_mb_new": new["peak"]["peak_rss_mb"],
                 "peak_rss_mb_old": old["peak"]["peak_rss_mb"] if old else None})
    for row in rows:
        for key in ("core_s_per_frame", "mb_per_frame", "peak_rss_mb"):
            row[f"{key}_ratio"] = _ratio(row.get(f"{key}_new"), row.get(f"{key}_old"))
    return rows


def _one_chain() -> dict[str, set[str]]:
    """Label -> the steps of one full chain: with the default method, and
    with aam_tps (names from this checkout)."""
    sys.path.insert(0, str(REPO))
    from d3dfacs import names
    later = (names.REGISTER_GLOBAL, names.SAMPLE_MESHES, names.PROCRUSTES, names.BUILD_MODEL)
    other = SECOND_CHAIN_METHOD
    return {f"one full chain (ingest..build_model), {names.DEFAULT_METHOD}":
            {"ingest", names.RASTERISE, names.DEFAULT_METHOD, *later},
            f"one full chain (ingest..build_model), {other}":
            {"ingest", names.RASTERISE, other, *(f"{s} ({other})" for s in later)}}


_ONE_CHAIN: dict[str, set[str]] = {}
_COLUMNS = ["step", "core_s_per_frame_new", "core_s_per_frame_old", "core_s_per_frame_ratio",
            "mb_per_frame_new", "mb_per_frame_old", "mb_per_frame_ratio",
            "peak_rss_mb_new", "peak_rss_mb_old", "peak_rss_mb_ratio", "ok_new", "ok_old"]


def _fmt(value, digits=3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "FAILED"
    return f"{value:.{digits}f}"


def _print(rows: list[dict], header: str) -> None:
    print(header)
    print(f"{'step':<52} {'core-s/frame new':>16} {'old':>7} {'new/old':>7}   "
          f"{'MB/frame new':>12} {'old':>7} {'new/old':>7}")
    for row in rows:
        if row["step"].startswith("peak RSS"):
            print(f"{row['step']:<52} {_fmt(row.get('peak_rss_mb_new'), 0):>16} "
                  f"{_fmt(row.get('peak_rss_mb_old'), 0):>7} "
                  f"{_fmt(row.get('peak_rss_mb_ratio'), 2):>7}")
            continue
        flag = "" if row.get("ok_new", True) and row.get("ok_old", True) else "  (a step FAILED)"
        print(f"{row['step']:<52} {_fmt(row.get('core_s_per_frame_new')):>16} "
              f"{_fmt(row.get('core_s_per_frame_old')):>7} "
              f"{_fmt(row.get('core_s_per_frame_ratio'), 2):>7}   "
              f"{_fmt(row.get('mb_per_frame_new'), 2):>12} {_fmt(row.get('mb_per_frame_old'), 2):>7} "
              f"{_fmt(row.get('mb_per_frame_ratio'), 2):>7}{flag}")


def _sizing(rows: list[dict]) -> list[dict]:
    """The "Scaling out" sizing table (``docs/scaling.md``), from the new layout's figures."""
    table = []
    for row in rows:
        if row["step"].startswith("peak RSS"):
            continue
        mb, s = row.get("mb_per_frame_new"), row.get("core_s_per_frame_new")
        table.append({
            "step": row["step"], "stored MB per frame": _fmt(mb, 2) if mb is not None else "",
            "full corpus": f"{mb * FULL_CORPUS_FRAMES / 1e3:,.0f} GB" if mb is not None else "",
            "s/frame per worker": _fmt(s, 2) if s is not None else "",
            "frames/hour/worker": f"{3600 / s:,.0f}" if s else "",
            "worker-hours, 47K frames": f"{s * FULL_CORPUS_FRAMES / 3600:.1f}" if s else ""})
    return table


def orchestrate(args) -> int:
    global _ONE_CHAIN
    _ONE_CHAIN = _one_chain()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_pipeline_"))
    work.mkdir(parents=True, exist_ok=True)
    rows_px, cols_px = (int(v) for v in args.resolution.lower().split("x"))
    raw, warm = work / "raw", work / "warm-raw"
    n_subjects = -(-args.sequences // TABLE2_SUBJECT_SEQUENCES)
    per_subject = min(args.sequences, TABLE2_SUBJECT_SEQUENCES)
    print(f"synthesising {args.sequences} sequence(s) x {args.frames} frames at "
          f"{rows_px}x{cols_px}, ~{args.vertices} vertices, into {raw}", file=sys.stderr)
    if not raw.exists():
        _synth(raw, ["--preset", "table2", "--frames", str(args.frames),
                     "--n-subjects", str(n_subjects), "--max-sequences", str(per_subject),
                     "--resolution", f"{rows_px}x{cols_px}", "--vertices", str(args.vertices)])
    if not warm.exists():
        _synth(warm, ["--preset", "tiny", "--frames", "4", "--n-subjects", "1",
                      "--max-sequences", "2"])
    checkout = None
    try:
        new = _measure("new", REPO, raw, warm, work / "new")
        old = None
        if not args.no_baseline:
            checkout = _baseline_checkout(args.baseline_ref, work)
            old = _measure("old", checkout, raw, warm, work / "old")
    finally:
        if checkout is not None:
            _remove_checkout(checkout)
    raw_mb_frame = _raw_bytes(raw) / 1e6 / new["frames"]
    rows = _table(new, old, raw_mb_frame)
    header = (f"bench_pipeline: {new['frames']} frames at {rows_px}x{cols_px} (~{args.vertices} "
              f"vertices), every step in process; new = {REPO}"
              + (f", old = {args.baseline_ref}" if old else ", no baseline"))
    _print(rows, header)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.csv}")
    if args.markdown:
        print()
        print(markdown_table(_sizing(rows)))
    layout = [{key: row.get(key) for key in _COLUMNS} for row in rows]
    frames = f"{args.sequences} sequence(s) x {args.frames} frames"
    write_result(result_name(f"pipeline_{args.frames}frames", args.quick),
                 {f"per step, full corpus = {FULL_CORPUS_FRAMES} frames": _sizing(rows),
                  ("this checkout (new) beside the baseline (old), same run" if old
                   else "this checkout, per step"): layout},
                 command=command_line(__file__), results_dir=args.results_dir,
                 meta={"corpus": frames, "UV map": args.resolution, "vertices": args.vertices,
                       "baseline": "none" if args.no_baseline else args.baseline_ref})
    if not args.workdir and not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", type=int, default=2, help="sequences (default 2)")
    parser.add_argument("--frames", type=int, default=4, help="frames per sequence (default 4)")
    parser.add_argument("--resolution", default="1024x1280", help="UV map ROWSxCOLS (paper size)")
    parser.add_argument("--vertices", type=int, default=30000, help="vertices per mesh (~30K)")
    parser.add_argument("--quick", action="store_true",
                        help="1 sequence x 3 frames at 256x320, 4000 vertices, no baseline")
    add_result_arguments(parser)
    parser.add_argument("--baseline-ref", default="b7216d3",
                        help="git ref of the previous layout (default b7216d3, main before issue 15)")
    parser.add_argument("--no-baseline", action="store_true", help="measure this checkout only")
    parser.add_argument("--csv", help="also write the table as CSV here")
    parser.add_argument("--markdown", action="store_true",
                        help="also print the README's Scaling-out table (new layout)")
    parser.add_argument("--workdir", help="keep corpora and stores here (reused if present)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    parser.add_argument("--driver", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--raw", help=argparse.SUPPRESS)
    parser.add_argument("--warm", help=argparse.SUPPRESS)
    parser.add_argument("--work", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.quick:
        args.sequences, args.frames, args.resolution, args.vertices = 1, 3, "256x320", 4000
        args.no_baseline = True
    return driver(args) if args.driver else orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
