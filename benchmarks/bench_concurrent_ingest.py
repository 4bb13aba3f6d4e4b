"""Two ``d3dfacs ingest RAW STORE`` processes at once, repeated: nothing dropped?

Run ``nice -n 10 .venv/bin/python benchmarks/bench_concurrent_ingest.py``
(``--trials 10`` by default, 2 with ``--quick``; ``--s3`` to use the moto S3 server of
``tests/s3_server.py`` instead of a local folder). Each trial ingests a
fresh 18-sequence corpus (3 subjects x 6 sequences x 3 frames) into a fresh
store with the attack's timing (``ingest R S & sleep 0.6; ingest R S``),
then counts the catalogued sequences against the 18 planted ones and runs
``check --deep``. Prints one line per trial and the totals.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import add_result_arguments, command_line, result_name, write_result


SEQUENCES = ["12", "26+25", "1", "4", "9+10+25", "1+2"]


def trial(raw: Path, url: str, cli_options: list[str]) -> tuple[list[int], int, float]:
    command = [sys.executable, "-m", "d3dfacs", "ingest", str(raw), url, "--workers", "1",
               "--batch-size", "1", "--no-progress", *cli_options]
    started = time.perf_counter()
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(0.6)
    second = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    for process in (first, second):
        process.communicate(timeout=900)
    return [first.returncode, second.returncode], 0, time.perf_counter() - started


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=None, help="default 10 (2 with --quick)")
    parser.add_argument("--quick", action="store_true", help="2 trials")
    parser.add_argument("--s3", action="store_true")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    trials = args.trials or (2 if args.quick else 10)
    from d3dfacs.store.check import check_store
    from d3dfacs.store import Store
    from d3dfacs.synth import generate_corpus

    server, options, cli_options = None, None, []
    if args.s3:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
        from s3_server import start_s3_server
        server = start_s3_server()
        options, cli_options = server.storage_options, server.cli_options
    dropped_total, damaged, rows = 0, 0, []
    with tempfile.TemporaryDirectory() as folder:
        raw = Path(folder) / "raw"
        generate_corpus(raw, preset="tiny", seed=0, progress=False, subjects=3, n_frames=3,
                        sequences=SEQUENCES)
        expected = 3 * len(SEQUENCES)
        for number in range(1, trials + 1):
            url = f"s3://{server.new_bucket()}/store" if server else str(Path(folder) / f"s{number}")
            codes, _, seconds = trial(raw, url, cli_options)
            found = len(Store.open(url, storage_options=options).table("sequences"))
            ok = check_store(url, storage_options=options, deep=True).ok
            dropped_total += expected - found
            damaged += not ok
            print(f"trial {number:2d}: exit codes {codes}, {found}/{expected} sequences, "
                  f"check --deep {'OK' if ok else 'DAMAGED'}, {seconds:.1f} s", flush=True)
            rows.append({"trial": number, "exit codes": " ".join(map(str, codes)),
                         "sequences found": found, "planted": expected,
                         "check --deep": "OK" if ok else "DAMAGED", "seconds": seconds})
    if server:
        server.stop()
    print(f"{trials} trials: {dropped_total} sequences dropped, {damaged} damaged stores")
    write_result(result_name("concurrent_ingest", args.quick),
                 {"totals": [{"trials": trials, "sequences dropped": dropped_total,
                              "damaged stores": damaged}], "trials": rows},
                 command=command_line(__file__, argv),
                 meta={"target": "moto S3" if args.s3 else "local folder",
                       "corpus": f"3 subjects x {len(SEQUENCES)} sequences x 3 frames",
                       "second ingest starts after": "0.6 s"},
                 results_dir=args.results_dir)


if __name__ == "__main__":
    main()
