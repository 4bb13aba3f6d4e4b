"""Deep fuzzing of the raw-format readers and of file-name scanning.

Run ``nice -n 10 .venv/bin/python benchmarks/fuzz_readers.py`` (default
10000 examples per target; ``--examples N`` to change). It runs
``tests/test_fuzz_readers.py`` with ``D3DFACS_FUZZ_EXAMPLES=N``: the same
deterministic (derandomized) inputs every run, each parsed output compared
with an independent decoding where one exists (Pillow for BMP, trimesh for
PLY, plain readings for OBJ vertices and ``.pts``, a regex oracle for file
names). Prints, per target, the examples Hypothesis ran and the seconds;
any escape (a non-d3dfacs exception) or wrong output fails the target.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

from _results import add_result_arguments, command_line, result_name, write_result


ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=None,
                        help="examples per target (default 10000; 200 with --quick)")
    parser.add_argument("--quick", action="store_true", help="200 examples per target")
    add_result_arguments(parser)
    args = parser.parse_args()
    args.examples = args.examples or (200 if args.quick else 10000)
    env = {**os.environ, "D3DFACS_FUZZ_EXAMPLES": str(args.examples)}
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                             str(ROOT / "tests" / "test_fuzz_readers.py"),
                             "--hypothesis-show-statistics", "--durations=0"],
                            capture_output=True, text=True, env=env, cwd=ROOT)
    text = result.stdout
    stats = re.findall(r"test_fuzz_readers\.py::(\w+):\n\n  - during generate phase "
                       r"\(([\d.]+) seconds\):\n    - Typical runtimes: [^\n]*\n    - "
                       r"(\d+) passing, (\d+) failing, and (\d+) invalid", text)
    print(f"{'target':34s} {'passing':>8s} {'failing':>8s} {'invalid':>8s} {'seconds':>8s}")
    for name, seconds, passing, failing, invalid in stats:
        print(f"{name:34s} {passing:>8s} {failing:>8s} {invalid:>8s} {float(seconds):8.1f}")
    print(text.strip().splitlines()[-1])
    write_result(result_name("fuzz_readers", args.quick),
                 {"targets": [{"target": name, "passing": int(passing), "failing": int(failing),
                               "invalid": int(invalid), "seconds": float(seconds)}
                              for name, seconds, passing, failing, invalid in stats],
                  "pytest": [{"summary": text.strip().splitlines()[-1]}]},
                 command=command_line(__file__), meta={"examples per target": args.examples},
                 results_dir=args.results_dir)
    if result.returncode:
        print(text[-5000:], result.stderr[-2000:], sep="\n")
    sys.exit(result.returncode)


if __name__ == "__main__":
    main()
