"""One writer for every benchmark's result files (issue 24).

A benchmark calls :func:`write_result` once per result with its rows; it
writes, in ``docs/results/`` (``--results-dir`` to change):

- ``NAME.json``: the rows, the command that produced them, the date, the git
  commit (and whether ``d3dfacs/`` or ``benchmarks/`` had uncommitted
  changes), the machine's cores and load average, Python's and the main
  packages' versions, and the benchmark's own ``meta`` (sizes, repeats);
- ``NAME.md``: a header line giving the command, date, commit and machine,
  then the rows as a markdown table (several tables when the result is a
  dict of row lists).

The docs include ``NAME.md`` between ``<!-- result: NAME -->`` and
``<!-- /result -->`` (``benchmarks/render_docs.py`` splices them), so a
figure in the docs is always a benchmark's output with its command.

Figures measured before this writer existed, whose benchmark is too long to
rerun in a release, are written by ``benchmarks/_transcribed.py`` through
:func:`write_result` with ``measured=DATE``: their header says they were
transcribed from the earlier docs and not re-measured in this release.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import math
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = ROOT / "docs" / "results"

# The packages whose version can move a benchmark's figures.
PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "zarr", "numcodecs", "numba",
            "opencv-python-headless", "scikit-image", "scikit-learn", "trimesh", "duckdb",
            "dask")


def add_result_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--results-dir``, the same spelling in every benchmark.

    (``--out`` already names a work folder in ``bench_table2.py``,
    ``bench_au_baseline.py`` and ``bench_registration_methods.py``.)
    """
    parser.add_argument("--results-dir", default=str(RESULTS_DIR),
                        help="where NAME.json and NAME.md are written (default docs/results)")


def result_name(base: str, quick: bool = False) -> str:
    """``base``, or ``base-quick`` for a reduced run (it never replaces the full one)."""
    return f"{base}-quick" if quick else base


def command_line(script: str, argv=None) -> str:
    """The command as a user would type it: ``python benchmarks/SCRIPT ARGS``."""
    args = sys.argv[1:] if argv is None else list(argv)
    args = _without_results_dir(args)
    return shlex.join(["python", f"benchmarks/{Path(script).name}", *args])


def _without_results_dir(args: list[str]) -> list[str]:
    # The output folder does not change the figures; leave it out of the command.
    kept, skip = [], False
    for arg in args:
        if skip:
            skip = False
        elif arg == "--results-dir":
            skip = True
        elif not arg.startswith("--results-dir="):
            kept.append(arg)
    return kept


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def _versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


def run_environment() -> dict:
    """Date, commit and machine of this run (what makes two runs comparable)."""
    dirty = bool(_git("status", "--porcelain", "--", "d3dfacs", "benchmarks"))
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _git("rev-parse", "HEAD") or None,
        "uncommitted_changes": dirty,
        "machine": {"cores": os.cpu_count(), "load_average": [round(x, 1) for x in os.getloadavg()],
                    "platform": platform.platform()},
        "versions": _versions(),
    }


def _clean(value):
    # JSON has no NaN or numpy scalars.
    if hasattr(value, "item") and not isinstance(value, (list, dict, str)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _tables(rows_or_dict) -> dict[str, list[dict]]:
    """Normalise to ``{title: rows}``; the title ``""`` is a result's only table."""
    if hasattr(rows_or_dict, "to_dict"):  # a pandas DataFrame
        rows_or_dict = rows_or_dict.to_dict("records")
    if isinstance(rows_or_dict, list):
        return {"": [dict(r) for r in rows_or_dict]}
    if all(isinstance(v, list) or hasattr(v, "to_dict") for v in rows_or_dict.values()):
        return {k: _tables(v)[""] for k, v in rows_or_dict.items()}
    return {"": [{"quantity": k, "value": v} for k, v in rows_or_dict.items()]}


def format_value(value) -> str:
    """A cell: floats to 3 significant digits (4 below 1), large ones whole."""
    value = _clean(value)
    if value is None:
        return ""
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value).replace("|", "\\|")
    size = abs(value)
    if size == 0:
        return "0"
    if size >= 1000:
        return f"{value:.0f}"
    if size >= 1:
        return f"{value:.3g}" if size < 100 else f"{value:.1f}".removesuffix(".0")
    if size >= 1e-3:
        return f"{value:.4g}"
    return f"{value:.2e}"


def markdown_table(rows: list[dict]) -> str:
    """Rows as a markdown table; a column empty in every row is left out."""
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    columns = [c for c in columns if any(format_value(r.get(c)) for r in rows)]
    lines = ["| " + " | ".join(format_value(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(format_value(row.get(c)) for c in columns) + " |" for row in rows]
    return "\n".join(lines)


def header_line(record: dict) -> str:
    if record.get("transcribed"):
        return (f"Measured {record['date']} by `{record['command']}`; **not re-measured in "
                f"this release** (transcribed from the earlier docs into "
                f"`docs/results/{record['name']}.json`).")
    machine = record["machine"]
    commit = (record["commit"] or "unknown")[:10] + (" + uncommitted changes"
                                                    if record["uncommitted_changes"] else "")
    return (f"Measured {record['date']} by `{record['command']}` (commit {commit}; "
            f"{machine['cores']} cores, load {machine['load_average'][0]}; "
            f"`docs/results/{record['name']}.json`).")


def render_markdown(record: dict) -> str:
    parts = [header_line(record)]
    meta = record.get("meta") or {}
    if record.get("transcribed") and set(meta) == {"conditions"}:
        parts.append(f"Conditions: {meta['conditions']}.")
    elif meta:
        parts.append("Parameters: " + ", ".join(f"{k} = {format_value(v)}"
                                                for k, v in meta.items()) + ".")
    for title, rows in record["tables"].items():
        if title:
            parts.append(f"**{title}**")
        parts.append(markdown_table(rows))
    return "\n\n".join(parts) + "\n"


def write_result(name: str, rows_or_dict, *, command: str, meta: dict | None = None,
                 results_dir=None, measured: str | None = None) -> Path:
    """Write ``NAME.json`` and ``NAME.md`` into ``results_dir``; return the JSON's path.

    Parameters
    ----------
    name : str
        The result's name (file stem; ``-quick`` for a reduced run,
        :func:`result_name`).
    rows_or_dict : list of dict, DataFrame, dict of lists of dict, or dict
        One table's rows; or ``{title: rows}`` for several tables; or a
        flat ``{quantity: value}`` dict (a two-column table).
    command : str
        The command that produced the figures (:func:`command_line`).
    meta : dict, optional
        The run's parameters (sizes, repeats, baselines), recorded and listed.
    measured : str, optional
        Only for figures transcribed from earlier docs: the date they were
        measured. The files then say they were not re-measured.
    """
    folder = Path(results_dir) if results_dir else RESULTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    if measured is None:
        record = {"name": name, "command": command, **run_environment()}
    else:
        record = {"name": name, "command": command, "date": measured, "transcribed": True,
                  "commit": None, "machine": None, "versions": None}
    record["meta"] = _clean(meta or {})
    record["tables"] = _clean(_tables(rows_or_dict))
    json_path = folder / f"{name}.json"
    json_path.write_text(json.dumps(record, indent=1) + "\n")
    (folder / f"{name}.md").write_text(render_markdown(record))
    print(f"wrote {json_path} and {name}.md")
    return json_path
