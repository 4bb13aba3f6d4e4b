"""Step 1 (``rasterise``) at paper size: core-seconds and stored MB per frame,
this checkout beside a previous commit in the same run (issue 15).

What it does
------------
1. Takes a paper-size store with its raw step ingested (``--store``, only
   read: it is copied), or makes one (``d3dfacs synth --preset table2``,
   1024x1280 UV maps, ~30K vertices, ``--sequences`` x ``--frames``, then
   ``d3dfacs ingest``).
2. For each layout -- this checkout ("new") and ``--baseline-ref`` ("old",
   by default ``7cc15c93``, before the fused fixed-point kernel and the
   zstd-1 image3d codec; checked out with ``git worktree add``) -- copies
   the store and runs a driver in a fresh interpreter that imports that
   layout's ``d3dfacs`` (``PYTHONPATH``; the old one with its own numba
   cache folder). The driver runs ``d3dfacs run COPY rasterise --serial
   --force`` in process once untimed (imports, numba cache loads), then
   ``--repeats`` times timed: process CPU time (``resource.getrusage`` of
   self + children, user + system) around each run.
3. Prints per layout the median and minimum core-s/frame and the MB/frame
   of the rasterise arrays (files under the catalogued ``array_path``),
   the ratios new/old, and checks that the two copies hold the same values
   array by array (``image3d``'s stored int16 codes, ``mask``, the face
   counts, ``coverage``).

Commands
--------
On the kept 2 x 12 frame paper-size store (about 3 minutes on 2 loaded
cores)::

    nice -n 10 .venv/bin/python benchmarks/bench_rasterise_step.py --store /tmp/bp12/new/store

From scratch (synthesises and ingests first)::

    nice -n 10 .venv/bin/python benchmarks/bench_rasterise_step.py --sequences 2 --frames 12
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _results import add_result_arguments, command_line, result_name, write_result


REPO = Path(__file__).resolve().parents[1]
STEP = "rasterise"


def _cpu_s() -> float:
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def _prefixes(store_dir: Path) -> dict[str, str]:
    """sequence_id -> array_path of the store's rasterise outputs."""
    import d3dfacs
    derived = d3dfacs.open_store(str(store_dir)).table("derived")
    derived = derived[derived["step"] == STEP]
    return dict(zip(derived["sequence_id"], derived["array_path"]))


def _tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def driver(args) -> int:
    """In one layout's interpreter: one untimed run, then ``repeats`` timed."""
    import d3dfacs
    from d3dfacs.cli import main
    store = args.store
    command = ["run", store, STEP, "--serial", "--force", "--quiet"]
    if main(command) != 0:
        raise SystemExit(f"bench_rasterise_step: {' '.join(command)} failed")
    core_s = []
    for _ in range(args.repeats):
        before = _cpu_s()
        rc = main(command)
        core_s.append(_cpu_s() - before)
        if rc != 0:
            raise SystemExit(f"bench_rasterise_step: {' '.join(command)} failed")
    prefixes = _prefixes(Path(store))
    stored = sum(_tree_bytes(Path(store) / "zarr" / p) for p in prefixes.values())
    frames = int(d3dfacs.open_store(store).table("sequences")["n_frames"].sum())
    Path(args.out).write_text(json.dumps({
        "d3dfacs": str(Path(d3dfacs.__file__).parent), "frames": frames,
        "core_s": core_s, "stored_bytes": stored}))
    return 0


def _measure(layout: str, source: Path, store: Path, work: Path, repeats: int) -> dict:
    copy = work / f"{layout}-store"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(store, copy)
    env = {**os.environ, "PYTHONPATH": str(source)}
    if layout == "old":  # its own numba cache folder: the layouts' kernels never mix
        env["NUMBA_CACHE_DIR"] = env["D3DFACS_NUMBA_CACHE_DIR"] = str(work / "numba-cache-old")
    out = work / f"{layout}.json"
    print(f"{layout}: {STEP} x {repeats + 1} with d3dfacs from {source}", file=sys.stderr,
          flush=True)
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--driver",
                    "--store", str(copy), "--repeats", str(repeats), "--out", str(out)],
                   check=True, env=env, cwd=str(work))
    result = json.loads(out.read_text())
    if Path(result["d3dfacs"]).resolve() != (source / "d3dfacs").resolve():
        raise SystemExit(f"bench_rasterise_step: the {layout} driver imported d3dfacs from "
                         f"{result['d3dfacs']}, not {source / 'd3dfacs'}")
    result["store"] = str(copy)
    return result


def same_values(store_a: Path, store_b: Path) -> list[str]:
    """The rasterise arrays whose values differ between two stores (empty if none)."""
    import numpy as np
    import zarr
    a, b = _prefixes(store_a), _prefixes(store_b)
    if a.keys() != b.keys():
        return [f"sequences differ: {sorted(a)} vs {sorted(b)}"]
    differ = []
    for seq in a:
        group_a = zarr.open_group(str(store_a / "zarr" / a[seq]), mode="r")
        group_b = zarr.open_group(str(store_b / "zarr" / b[seq]), mode="r")
        for name in ("image3d", "mask", "degenerate_faces", "flipped_faces", "coverage"):
            x, y = group_a[name], group_b[name]
            equal = x.dtype == y.dtype and x.shape == y.shape and all(
                np.array_equal(np.asarray(x[i]), np.asarray(y[i])) for i in range(x.shape[0]))
            if not equal:
                differ.append(f"{seq} {name}")
    return differ


def _synth_store(work: Path, sequences: int, frames: int) -> Path:
    raw, store = work / "raw", work / "source-store"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = [sys.executable, "-m", "d3dfacs"]
    if not raw.exists():
        subprocess.run([*run, "synth", str(raw), "--preset", "table2", "--frames", str(frames),
                        "--n-subjects", "1", "--max-sequences", str(sequences),
                        "--workers", "1", "--quiet", "--no-groundtruth"],
                       check=True, env=env, stdout=subprocess.DEVNULL)
    if not store.exists():
        subprocess.run([*run, "ingest", str(raw), str(store), "--workers", "1", "--quiet"],
                       check=True, env=env, stdout=subprocess.DEVNULL)
    return store


def _row(label: str, result: dict) -> dict:
    frames = result["frames"]
    return {"layout": label, "median": statistics.median(result["core_s"]) / frames,
            "min": min(result["core_s"]) / frames,
            "mb": result["stored_bytes"] / 1e6 / frames}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", help="a store with raw ingested (copied, never modified)")
    parser.add_argument("--sequences", type=int, default=2, help="without --store (<= 8)")
    parser.add_argument("--frames", type=int, default=12, help="without --store")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per layout")
    parser.add_argument("--baseline-ref", default="7cc15c93")
    parser.add_argument("--workdir", help="kept; default a temporary folder, removed")
    parser.add_argument("--driver", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true",
                        help="without --store: 1 sequence x 3 frames, 1 timed run per layout")
    add_result_arguments(parser)
    args = parser.parse_args()
    if args.quick:
        args.sequences, args.frames, args.repeats = 1, 3, 1
    if args.driver:
        return driver(args)
    sys.path.insert(0, str(REPO))  # this checkout's d3dfacs compares the stores
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_rasterise_step_"))
    work.mkdir(parents=True, exist_ok=True)
    store = Path(args.store) if args.store else _synth_store(work, args.sequences, args.frames)
    checkout = work / "baseline"
    try:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--force",
                        str(checkout), args.baseline_ref], check=True, stdout=subprocess.DEVNULL)
        old = _measure("old", checkout, store, work, args.repeats)
        new = _measure("new", REPO, store, work, args.repeats)
        differ = same_values(Path(old["store"]), Path(new["store"]))
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(checkout)],
                       check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    rows = [_row(f"old ({args.baseline_ref})", old), _row("new (this checkout)", new)]
    print(f"\n## {STEP}, {new['frames']} paper-size frames, {args.repeats} timed runs per layout")
    print(f"{'layout':24s} {'core-s/frame median':>20s} {'min':>7s} {'MB/frame':>9s}")
    for row in rows:
        print(f"{row['layout']:24s} {row['median']:20.4f} {row['min']:7.4f} {row['mb']:9.3f}")
    print(f"{'ratio new/old':24s} {rows[1]['median'] / rows[0]['median']:20.3f} "
          f"{rows[1]['min'] / rows[0]['min']:7.3f} {rows[1]['mb'] / rows[0]['mb']:9.3f}")
    print("stored values: " + ("identical (image3d int16 codes, mask, face counts, coverage)"
                               if not differ else "DIFFER: " + ", ".join(differ)))
    ratio = {"layout": "ratio new/old", "median": rows[1]["median"] / rows[0]["median"],
             "min": rows[1]["min"] / rows[0]["min"], "mb": rows[1]["mb"] / rows[0]["mb"]}
    write_result(result_name("rasterise_step", args.quick),
                 [{"layout": r["layout"], "core-s/frame median": r["median"],
                   "core-s/frame min": r["min"], "MB/frame": r["mb"]} for r in rows + [ratio]],
                 command=command_line(__file__), results_dir=args.results_dir,
                 meta={"frames": new["frames"], "timed runs per layout": args.repeats,
                       "stored values": "identical" if not differ else "DIFFER: " + ", ".join(differ)})
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
