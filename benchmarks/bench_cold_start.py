"""Cold start: a user's first tiny job after installing d3dfacs (issue 15).

For this checkout (and ``--baseline-ref REF``, checked out with ``git
worktree add``), makes a fresh venv and follows the README's setup step:
``pip install -e`` into it, then ``d3dfacs compile`` (timed on its own: it
is part of the install). With the kernel cache pointed at an empty folder
(``XDG_CACHE_HOME``) it then times, twice,

    d3dfacs synth OUT/raw --preset tiny
    d3dfacs ingest OUT/raw OUT/store
    d3dfacs run OUT/store rasterise

printing wall and CPU seconds (children's rusage) of the first run and the
second (kernels cached), and per command. The same job is also timed with
another empty cache and no ``d3dfacs compile`` (the first run compiles), the
figure of a user who skips the setup step. A ref without the command (the
baseline) gets only that row. The ratios are taken in the same run.

Run::

    python benchmarks/bench_cold_start.py --baseline-ref b7216d3
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import add_result_arguments, command_line, result_name, write_result


REPO = Path(__file__).resolve().parents[1]


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _install(source: Path, venv: Path) -> Path:
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "-e", str(source)], check=True)
    return venv / "bin" / "d3dfacs"


COMMANDS = ("synth", "ingest", "run")


def _job(cli: Path, out: Path, env: dict) -> dict:
    """Wall and CPU seconds of the three commands in a fresh OUT (and each's wall)."""
    shutil.rmtree(out, ignore_errors=True)
    commands = [["synth", str(out / "raw"), "--preset", "tiny"],
                ["ingest", str(out / "raw"), str(out / "store")],
                ["run", str(out / "store"), "rasterise"]]
    row = {}
    wall, cpu = time.perf_counter(), _children_cpu()
    for command in commands:
        started = time.perf_counter()
        subprocess.run([str(cli), *command, "--quiet"], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        row[command[0]] = time.perf_counter() - started
    row["wall"], row["cpu"] = time.perf_counter() - wall, _children_cpu() - cpu
    return row


def _compile(cli: Path, env: dict) -> float | None:
    """Wall seconds of ``d3dfacs compile``, or None for a version without it."""
    started = time.perf_counter()
    done = subprocess.run([str(cli), "compile"], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    return time.perf_counter() - started if done.returncode == 0 else None


def _fresh_env(cache: Path) -> dict:
    env = {**os.environ, "XDG_CACHE_HOME": str(cache)}
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("D3DFACS_NUMBA_CACHE_DIR", None)
    return env


def measure(source: Path, work: Path) -> dict:
    """Rows ``setup as in the README`` (compile, then the job) and ``no compile``."""
    cli = _install(source, work / "venv")
    rows = {}
    env = _fresh_env(work / "cache-setup")
    compiled = _compile(cli, env)
    if compiled is not None:
        rows["README setup"] = {"compile": compiled, "first": _job(cli, work / "out", env),
                                "second": _job(cli, work / "out", env)}
    env = _fresh_env(work / "cache-bare")
    rows["no compile step"] = {"compile": None, "first": _job(cli, work / "out", env),
                               "second": _job(cli, work / "out", env)}
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline-ref", default=None,
                        help="also measure this git ref (e.g. b7216d3, before issue 15)")
    add_result_arguments(parser)
    args = parser.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="d3dfacs-cold-") as tmp:
        tmp = Path(tmp)
        for kind, row in measure(REPO, tmp / "new").items():
            rows[f"this checkout, {kind}"] = row
        if args.baseline_ref:
            tree = tmp / "baseline-src"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q",
                            str(tree), args.baseline_ref], check=True)
            try:
                for kind, row in measure(tree, tmp / "old").items():
                    rows[f"{args.baseline_ref}, {kind}"] = row
            finally:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                                str(tree)], check=False)
    _print(rows, args.baseline_ref)
    table = [{"install": name, "compile wall s": r["compile"],
              "first run wall s": r["first"]["wall"],
              **{f"first {c} s": r["first"][c] for c in COMMANDS},
              "first CPU s": r["first"]["cpu"], "second run wall s": r["second"]["wall"],
              "second CPU s": r["second"]["cpu"]} for name, r in rows.items()]
    write_result("cold_start", table, command=command_line(__file__, argv),
                 results_dir=args.results_dir,
                 meta={"job": "synth --preset tiny; ingest; run rasterise",
                       "kernel cache": "empty XDG_CACHE_HOME per row"})
    return 0


def _print(rows: dict, baseline: str | None) -> None:
    print("| install | compile wall s | first run wall s (synth / ingest / run) | first CPU s "
          "| second run wall s (synth / ingest / run) | second CPU s |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        parts = [f"{r[k]['wall']:.1f} ({' / '.join(f'{r[k][c]:.1f}' for c in COMMANDS)})"
                 for k in ("first", "second")]
        compiled = "-" if r["compile"] is None else f"{r['compile']:.1f}"
        print(f"| {name} | {compiled} | {parts[0]} | {r['first']['cpu']:.1f} | {parts[1]} | "
              f"{r['second']['cpu']:.1f} |")
    old = rows.get(f"{baseline}, no compile step")
    for kind in ("README setup", "no compile step"):
        new = rows.get(f"this checkout, {kind}")
        if old and new:
            print(f"{kind}: first run wall new/old "
                  f"{new['first']['wall'] / old['first']['wall']:.2f}, second "
                  f"{new['second']['wall'] / old['second']['wall']:.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
