"""Benchmark catalogue queries at 519 and 1,000,000 sequence rows.

Run ``.venv/bin/python benchmarks/bench_query.py`` (519 and 1M rows) or add
``--quick`` (519 and 100K rows). A store is built with a synthetic
``sequences``/``au_codes``/``subjects`` catalogue (combos drawn from the
Table 1 frequencies), then each query is timed (median of repeats, the
store's tables already loaded, as in an interactive session):

* ``Store.sequences(...)`` — the AU filter pushed down to the
  ``au_mask_lo/hi`` bitmask columns with ``pyarrow.compute``;
* the same through DuckDB SQL on the bitmask and with ``list_has_all``
  (each call opens a connection and reads the Parquet file);
* the baseline a user would otherwise write: pandas with a Python
  ``set``-containment ``apply`` over the ``aus`` lists.

The ratio column is the baseline's time over each method's.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from d3dfacs.store.schema import au_mask
from d3dfacs.facs import vocabulary
from d3dfacs.store import Store

from _results import add_result_arguments, command_line, result_name, write_result


def synthetic_catalogue(n: int, seed: int = 0):
    """``sequences``, ``au_codes`` and ``subjects`` frames with ``n`` sequences."""
    rng = np.random.default_rng(seed)
    vocab = vocabulary()
    table1 = vocab.dropna(subset=["d3dfacs_total"])
    codes = table1.index.to_numpy()
    weights = table1["d3dfacs_total"].to_numpy(float)
    weights /= weights.sum()
    subjects = ["Adrian", "Darren", "Eva", "Gwenda", "Helen", "James", "Joe", "Kornelia",
                "Michaela", "Nat"]
    sizes = rng.choice([1, 2, 3, 4, 5, 6], size=n, p=[0.3, 0.3, 0.2, 0.1, 0.06, 0.04])
    # Each row's codes: weighted draws without replacement (vectorised via Gumbel top-k).
    keys = np.log(weights)[None, :] + rng.gumbel(size=(n, len(codes)))
    order = np.argsort(-keys, axis=1)[:, :6]
    aus = [np.sort(codes[order[i, :sizes[i]]]).tolist() for i in range(n)]
    lo = np.zeros(n, np.uint64)
    hi = np.zeros(n, np.uint64)
    for i, row in enumerate(aus):
        a, b = au_mask(row)
        lo[i], hi[i] = a, b
    letters = np.array(list("ABCDE"))
    subject = np.array(subjects)[rng.integers(0, len(subjects), n)]
    ids = [f"{s}/{'+'.join(map(str, a))}#{i}" for i, (s, a) in enumerate(zip(subject, aus))]
    n_frames = rng.integers(60, 120, n).astype(np.int32)
    now = pd.Timestamp.now(tz="UTC")
    sequences = pd.DataFrame({
        "sequence_id": ids, "subject": subject, "folder": ["+".join(map(str, a)) for a in aus],
        "combo": ["+".join(map(str, a)) for a in aus], "aus": aus, "au_mask_lo": lo,
        "au_mask_hi": hi, "n_codes": sizes.astype(np.int16), "peak_frame": (n_frames // 2),
        "n_frames": n_frames, "first_frame": 0, "last_frame": n_frames - 1, "has_gap": False,
        "source": "coding_sheet", "array_prefix": [f"sequences/{i}/raw/k" for i in ids],
        "content_hash": "h", "format": "obj", "ingested_at": now})
    flat_ids = np.repeat(ids, sizes)
    flat_codes = np.concatenate([np.asarray(a) for a in aus]).astype(np.int16)
    levels = rng.integers(0, 6, len(flat_codes)).astype(np.int8)
    au_codes = pd.DataFrame({
        "sequence_id": flat_ids, "code": flat_codes,
        "token": flat_codes.astype(str), "intensity": np.where(levels > 0, letters[np.maximum(levels - 1, 0)], ""),
        "intensity_level": levels, "laterality": "", "kind": "AU", "region": ""})
    subject_rows = pd.DataFrame({"subject_id": range(len(subjects)), "subject": subjects,
                                 "facs_expert": [s in ("Gwenda", "Helen", "Kornelia", "Michaela")
                                                 for s in subjects],
                                 "n_sequences": 0, "n_frames": 0})
    return sequences, au_codes, subject_rows


def timed(function, repeats: int) -> tuple[float, object]:
    result = function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def run(n: int, root: Path, repeats: int) -> list[dict]:
    sequences, au_codes, subjects = synthetic_catalogue(n)
    store = Store.create(root / f"store_{n}")
    store.commit({"sequences": sequences, "au_codes": au_codes, "subjects": subjects})
    store = Store.open(root / f"store_{n}")
    store.arrow_table("sequences"), store.arrow_table("au_codes"), store.arrow_table("subjects")
    frame = store.table("sequences")
    from d3dfacs.store.query import connect, select_sequences
    connection = connect(store)
    wanted = {17, 25}
    mask = (1 << 17) | (1 << 25)
    queries = {
        "all_of 17+25": {
            "Store.sequences -> DataFrame": lambda: store.sequences(all_of="17+25"),
            "select_sequences -> Arrow": lambda: select_sequences(store, all_of="17+25"),
            "DuckDB bitmask (store.sql, cached)": lambda: store.sql(
                f"SELECT * FROM sequences WHERE (au_mask_lo & {mask}::UBIGINT) = {mask}::UBIGINT"),
            "DuckDB bitmask (open connection)": lambda: connection.sql(
                f"SELECT * FROM sequences WHERE (au_mask_lo & {mask}::UBIGINT) = {mask}::UBIGINT").to_arrow_table(),
            "DuckDB list_has_all (open conn.)": lambda: connection.sql(
                "SELECT * FROM sequences WHERE list_has_all(aus, [17, 25])").to_arrow_table(),
            "baseline pandas apply(set)": lambda: frame[frame["aus"].apply(
                lambda a: wanted <= set(a))],
        },
        "any_of 12+15, none_of 25, Joe": {
            "Store.sequences -> DataFrame": lambda: store.sequences(
                any_of="12+15", none_of="25", subject="Joe"),
            "baseline pandas apply(set)": lambda: frame[
                frame["aus"].apply(lambda a: bool({12, 15} & set(a)) and 25 not in set(a))
                & (frame["subject"] == "Joe")],
        },
        "all_of 17+25, min_intensity C": {
            "Store.sequences -> DataFrame": lambda: store.sequences(
                all_of="17+25", min_intensity="C"),
        },
    }
    results = []
    for query, methods in queries.items():
        timings = {}
        for method, function in methods.items():
            slow = "baseline" in method and n >= 100_000
            seconds, result = timed(function, max(1, repeats // 3) if slow else repeats)
            timings[method] = (seconds, len(result))
        base = next((t for m, (t, _) in timings.items() if "baseline" in m), None)
        if len({count for _, count in timings.values()}) != 1:
            raise AssertionError(f"{query}: methods disagree: {timings}")
        for method, (seconds, count) in timings.items():
            results.append({"rows": n, "query": query, "method": method, "ms": seconds * 1e3,
                            "ratio": base / seconds if base else float("nan"), "matches": count})
    connection.close()
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="519 and 100K rows")
    parser.add_argument("--repeats", type=int, default=7)
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    sizes = (519, 100_000) if args.quick else (519, 1_000_000)
    print(f"bench_query: median of {args.repeats} runs; ratio = baseline ms / method ms")
    print(f"{'rows':>8s}  {'query':30s} {'method':33s} {'ms':>9s} {'ratio':>7s} {'matches':>8s}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for r in run(n, Path(tmp), args.repeats):
                rows.append({**r, "ratio": r["ratio"] if not np.isnan(r["ratio"]) else None})
                ratio = "" if np.isnan(r["ratio"]) else f"{r['ratio']:7.1f}"
                print(f"{r['rows']:>8d}  {r['query']:30s} {r['method']:33s} {r['ms']:9.2f} "
                      f"{ratio:>7s} {r['matches']:>8d}")
    write_result(result_name("query", args.quick),
                 [{"rows": r["rows"], "query": r["query"], "method": r["method"], "ms": r["ms"],
                   "ratio (baseline ms / ms)": r["ratio"], "matches": r["matches"]} for r in rows],
                 command=command_line(__file__, argv),
                 meta={"median of": args.repeats, "baseline": "pandas apply(set) over aus"},
                 results_dir=args.results_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
