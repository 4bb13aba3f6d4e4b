"""``d3dfacs check``: verify a store end to end, and repair what can be repaired.

What is checked (each finding is a :class:`Problem` naming the file):

=====================  =========================================================
kind                   meaning
=====================  =========================================================
``current``            ``catalog/CURRENT`` missing or not a valid manifest
``version_missing``    ``CURRENT`` names a version whose folder or files are gone
``table_missing``      a table file the manifest lists does not exist
``table_checksum``     a table's bytes do not match the manifest's SHA-256
``table_unreadable``   a table is not readable Parquet (e.g. truncated)
``table_schema``       a table's columns/types are not those of the schema
``bad_path``           a catalogue path with ``..``, absolute or empty parts
``zarr_root``          ``zarr/zarr.json`` missing or without the store attribute
``prefix_incomplete``  a catalogued prefix is missing or not marked complete
``bad_metadata``       an array's ``zarr.json`` is not valid Zarr v3 metadata
``missing_object``     a chunk (or metadata) in the prefix's inventory is gone
``unreadable_chunk``   with ``deep``: a chunk that does not decode
=====================  =========================================================

Repair (:func:`repair_store`) never edits a file in place and never deletes
data: a damaged ``CURRENT`` or table is fixed by publishing, as a new
version, the newest older version that checks out (rollback); damaged
array prefixes are moved under ``zarr/_quarantine/`` and the catalogue rows
that refer to them (a sequence and everything derived from it, or one
``derived`` row) are removed in a new version, with an ``ingest_errors``
row each, so a rerun of ``ingest``/``run`` recomputes them.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Iterable, Mapping

import pandas as pd

from . import catalogue
from .catalogue import TABLE_NAMES
from .errors import D3dfacsError, StoreError
from .store import ROOT_ATTR, Store, _join, check_relative_path

QUARANTINE = "_quarantine"


@dataclass
class Problem:
    """One finding of :func:`check_store`."""

    kind: str
    path: str
    detail: str
    sequence_id: str | None = None
    step: str | None = None
    prefix: str | None = None  # the catalogued array prefix it belongs to

    def __str__(self) -> str:
        owner = f" [{self.sequence_id}{' ' + self.step if self.step else ''}]" if self.sequence_id else ""
        return f"{self.kind:18s} {self.path}{owner}: {self.detail}"


@dataclass
class CheckReport:
    """What :func:`check_store` found (and :func:`repair_store` did)."""

    url: str
    problems: list[Problem] = field(default_factory=list)
    checked: dict = field(default_factory=dict)
    repaired: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def table(self) -> pd.DataFrame:
        return pd.DataFrame([vars(p) for p in self.problems],
                            columns=["kind", "path", "detail", "sequence_id", "step", "prefix"])

    def summary(self) -> str:
        counts = ", ".join(f"{v} {k}" for k, v in self.checked.items())
        lines = [f"store {self.url}: checked {counts}",
                 "OK: no damage found" if self.ok else f"DAMAGED: {len(self.problems)} problem(s)"]
        lines += [f"  {p}" for p in self.problems]
        lines += [f"  repaired: {r}" for r in self.repaired]
        return "\n".join(lines)


# -- checking ---------------------------------------------------------------------

def _manifest_problems(fs, root: str, manifest: Mapping, label: str) -> tuple[list[Problem], dict]:
    """Problems of the tables a manifest lists, and the tables that read fine."""
    problems, tables = [], {}
    for name in TABLE_NAMES:
        entry = manifest["tables"][name]
        try:
            relative = check_relative_path(entry["path"], f"table {name!r} path", label)
        except StoreError as error:
            problems.append(Problem("bad_path", f"{label}", str(error)))
            continue
        path = _join(root, "catalog", relative)
        try:
            data = fs.cat_file(path)
        except FileNotFoundError:
            problems.append(Problem("table_missing", f"catalog/{relative}",
                                    f"table {name!r} listed in {label} is missing"))
            continue
        found = hashlib.sha256(data).hexdigest()
        try:
            table = catalogue.table_from_parquet(name, data, source=f"catalog/{relative}")
        except StoreError as error:
            problems.append(Problem("table_unreadable", f"catalog/{relative}",
                                    f"{len(data)} bytes (manifest: {entry.get('bytes')}): {error}"))
            continue
        except D3dfacsError as error:  # SchemaError
            problems.append(Problem("table_schema", f"catalog/{relative}", str(error)))
            continue
        if found != entry["sha256"]:
            problems.append(Problem("table_checksum", f"catalog/{relative}",
                                    f"SHA-256 {found[:12]}... but the manifest says "
                                    f"{entry['sha256'][:12]}..."))
            continue
        tables[name] = table
    return problems, tables


def _read_manifest(fs, root: str, relative: str) -> tuple[dict | None, Problem | None]:
    try:
        data = fs.cat_file(_join(root, "catalog", relative))
    except FileNotFoundError:
        return None, Problem("current" if relative == "CURRENT" else "version_missing",
                             f"catalog/{relative}", "missing")
    try:
        return catalogue.parse_manifest(data, f"catalog/{relative}"), None
    except StoreError as error:
        return None, Problem("current" if relative == "CURRENT" else "version_missing",
                             f"catalog/{relative}", str(error))


def _catalogued_prefixes(tables: Mapping) -> list[tuple[str, str, str | None]]:
    """``(prefix, sequence_id, step)`` of every prefix the catalogue refers to
    (``step`` is None for a sequence's raw arrays)."""
    found = []
    if "sequences" in tables:
        for row in tables["sequences"].select(["sequence_id", "array_prefix"]).to_pylist():
            found.append((row["array_prefix"], row["sequence_id"], None))
    if "derived" in tables:
        for row in tables["derived"].select(["sequence_id", "step", "array_path", "status"]).to_pylist():
            if row["array_path"] and row["status"] == "done":
                found.append((row["array_path"], row["sequence_id"], row["step"]))
    return found


def _prefix_problems(store: Store, prefix: str, sequence_id: str, step: str | None,
                     deep: bool) -> list[Problem]:
    fs = store.fs
    where = f"zarr/{prefix}"
    try:
        check_relative_path(prefix, "array prefix", "catalogue")
    except StoreError as error:
        return [Problem("bad_path", f"catalog: {prefix!r}", str(error), sequence_id, step)]
    base = store._path("zarr", prefix)
    try:
        group_meta = json.loads(fs.cat_file(_join(base, "zarr.json")))
    except FileNotFoundError:
        return [Problem("prefix_incomplete", where, "the prefix (its zarr.json) is missing",
                        sequence_id, step)]
    except (ValueError, UnicodeDecodeError) as error:
        return [Problem("bad_metadata", f"{where}/zarr.json", f"not JSON: {error}",
                        sequence_id, step)]
    attrs = group_meta.get("attributes", {}) if isinstance(group_meta, dict) else {}
    if not attrs.get("complete"):
        return [Problem("prefix_incomplete", where, "not marked complete (a writer stopped "
                        "before finishing it)", sequence_id, step)]
    fs.invalidate_cache(base)
    present = {p[len(base) + 1:] for p in fs.find(base)}
    problems = []
    inventory = attrs.get("objects")
    if isinstance(inventory, list):
        missing = sorted(set(inventory) - present)
        if missing:
            problems.append(Problem("missing_object", f"{where}/{missing[0]}",
                                    f"{len(missing)} object(s) of the prefix's inventory are "
                                    f"gone: {', '.join(missing[:5])}", sequence_id, step))
    for key in sorted(k for k in present if k.endswith("zarr.json")):
        problem = _array_metadata_problem(fs, base, key, where)
        if problem is not None:
            problem.sequence_id, problem.step = sequence_id, step
            problems.append(problem)
    if deep and not problems:
        problems += _deep_problems(store, prefix, sequence_id, step)
    return problems


def _owned(problems: list[Problem], prefix: str) -> list[Problem]:
    for problem in problems:
        problem.prefix = prefix
    return problems


def _array_metadata_problem(fs, base: str, key: str, where: str) -> Problem | None:
    from zarr.core.metadata.v3 import ArrayV3Metadata
    try:
        meta = json.loads(fs.cat_file(_join(base, key)))
    except (ValueError, UnicodeDecodeError) as error:
        return Problem("bad_metadata", f"{where}/{key}", f"not JSON: {error}")
    if not isinstance(meta, dict) or meta.get("zarr_format") != 3:
        return Problem("bad_metadata", f"{where}/{key}", "not Zarr v3 metadata")
    if meta.get("node_type") == "array":
        try:
            ArrayV3Metadata.from_dict(dict(meta))
        except Exception as error:  # zarr raises ValueError/TypeError/KeyError alike
            return Problem("bad_metadata", f"{where}/{key}",
                           f"invalid array metadata: {type(error).__name__}: {error}")
    elif meta.get("node_type") != "group":
        return Problem("bad_metadata", f"{where}/{key}", f"node_type {meta.get('node_type')!r}")
    return None


def _deep_problems(store: Store, prefix: str, sequence_id: str, step) -> list[Problem]:
    import zarr
    problems = []
    group = store.zarr_root[prefix]
    for name, array in group.arrays():
        try:
            step_rows = array.chunks[0] if array.ndim else 1
            for start in range(0, max(array.shape[0] if array.ndim else 1, 1), step_rows):
                # One leading-axis chunk row at a time: bounded memory.
                array[start:start + step_rows] if array.ndim else array[...]
        except Exception as error:  # a codec error: the bytes are damaged
            problems.append(Problem("unreadable_chunk", f"zarr/{prefix}/{name}",
                                    f"{type(error).__name__}: {error}", sequence_id, step))
    for name, child in group.groups():
        if isinstance(child, zarr.Group):
            problems += _deep_problems(store, f"{prefix}/{name}", sequence_id, step)
    return problems


def check_store(url, *, storage_options: Mapping | None = None,
                deep: bool = False) -> CheckReport:
    """Check a store: catalogue, tables, Zarr root, every catalogued prefix.

    Parameters
    ----------
    url : str or path
    storage_options : dict, optional
    deep : bool
        Also decode every chunk of every catalogued array (reads all bytes).

    Returns
    -------
    CheckReport
        ``ok`` when nothing is wrong.
    """
    url, fs, root = Store._resolve(url, storage_options)
    report = CheckReport(str(url))
    manifest, problem = _read_manifest(fs, root, "CURRENT")
    if problem is not None:
        report.problems.append(problem)
        return report
    problems, tables = _manifest_problems(fs, root, manifest, "catalog/CURRENT")
    if any(p.kind == "table_missing" for p in problems) and not fs.exists(
            _join(root, "catalog", catalogue.version_dir(manifest["version"]))):
        report.problems.append(Problem("version_missing", "catalog/CURRENT",
                                       f"names version {manifest['version']}, whose folder "
                                       f"{catalogue.version_dir(manifest['version'])} is gone"))
    report.problems += problems
    report.checked["tables"] = len(TABLE_NAMES)
    store = Store(url, fs, root, "r", storage_options)
    try:
        attrs = json.loads(fs.cat_file(store._path("zarr", "zarr.json"))).get("attributes", {})
        if not isinstance(attrs.get(ROOT_ATTR), dict):
            raise ValueError(f"no {ROOT_ATTR!r} attribute")
    except (FileNotFoundError, ValueError, UnicodeDecodeError, AttributeError) as error:
        report.problems.append(Problem("zarr_root", "zarr/zarr.json", str(error) or "missing"))
        return report
    prefixes = _catalogued_prefixes(tables)
    for prefix, sequence_id, step in prefixes:
        report.problems += _owned(_prefix_problems(store, prefix, sequence_id, step, deep),
                                  prefix)
    report.checked["prefixes"] = len(prefixes)
    return report


# -- repairing ----------------------------------------------------------------------

def _rollback_target(fs, root: str) -> dict | None:
    """The newest catalogue version whose manifest and tables all check out."""
    store = Store("", fs, root, "r", None)
    for version in reversed(store._version_numbers()):
        manifest, problem = _read_manifest(fs, root, f"{catalogue.version_dir(version)}/MANIFEST.json")
        if problem is None and not _manifest_problems(fs, root, manifest, f"v{version}")[0]:
            return manifest
    return None


def _publish_rollback(fs, root: str, url: str, storage_options, reason: str,
                      report: CheckReport) -> None:
    target = _rollback_target(fs, root)
    if target is None:
        raise StoreError(f"{url}: no intact catalogue version to roll back to ({reason})")
    store = Store(url, fs, root, "r+", storage_options)
    with store.lock():
        numbers = store._version_numbers() + [target["version"]]
        current, _ = _read_manifest(fs, root, "CURRENT")
        if current is not None:  # its folder may be gone: do not reuse its number
            numbers.append(current["version"])
        version = max(numbers) + 1
        manifest = catalogue.make_manifest(
            version, target["tables"], parent=target["version"],
            message=f"check --repair: rolled back to v{target['version']} ({reason})")
        store._publish(manifest)
    report.repaired.append(f"catalogue rolled back to version {target['version']} "
                           f"(published as {version}): {reason}")


def repair_store(url, *, storage_options: Mapping | None = None,
                 deep: bool = False) -> CheckReport:
    """Check, then repair: roll the catalogue back past damaged tables,
    quarantine damaged prefixes and drop the rows that refer to them.

    Returns
    -------
    CheckReport
        The findings of the first check, with ``repaired`` listing what was
        done. Check again to confirm (``check_store(url).ok``).
    """
    url, fs, root = Store._resolve(url, storage_options)
    report = check_store(url, storage_options=storage_options, deep=deep)
    catalogue_kinds = {"current", "version_missing", "table_missing", "table_checksum",
                       "table_unreadable", "table_schema"}
    catalogue_damage = [p for p in report.problems if p.kind in catalogue_kinds
                        or (p.kind == "bad_path" and p.path.startswith("catalog/"))]
    if catalogue_damage:
        _publish_rollback(fs, root, str(url), storage_options,
                          "; ".join(f"{p.kind} {p.path}" for p in catalogue_damage[:3]), report)
        after = check_store(url, storage_options=storage_options, deep=deep)
        array_damage = after.problems
    else:
        array_damage = report.problems
    if any(p.kind == "zarr_root" for p in array_damage):
        raise StoreError(f"{url}: zarr/zarr.json is damaged; restore it from a backup "
                         "(check does not rewrite the root group)")
    if array_damage:
        _quarantine(Store.open(url, storage_options=storage_options, mode="r+"),
                    array_damage, report)
    return report


def _quarantine(store: Store, problems: Iterable[Problem], report: CheckReport) -> None:
    problems = list(problems)
    bad_sequences = sorted({p.sequence_id for p in problems if p.step is None and p.sequence_id})
    bad_derived = sorted({(p.sequence_id, p.step) for p in problems if p.step is not None})
    moved = set()
    for problem in problems:
        prefix = problem.prefix
        if prefix is None or problem.kind == "bad_path" or prefix in moved:
            continue
        source = store._path("zarr", prefix)
        if store.fs.exists(source):
            stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
            store.fs.mv(source, store._path("zarr", QUARANTINE, stamp, prefix), recursive=True)
            report.repaired.append(f"moved zarr/{prefix} to zarr/{QUARANTINE}/{stamp}/{prefix}")
        moved.add(prefix)
    tables = {name: store.table(name) for name in TABLE_NAMES if name != "subjects"}
    updates = {}
    if bad_sequences:
        for name in ("sequences", "frames", "au_codes", "annotations", "derived"):
            frame = tables[name]
            updates[name] = frame[~frame["sequence_id"].isin(bad_sequences)]
    derived = updates.get("derived", tables["derived"])
    if bad_derived:
        keys = pd.MultiIndex.from_frame(derived[["sequence_id", "step"]])
        derived = derived[~keys.isin(bad_derived)]
        updates["derived"] = derived
    now = datetime.now(timezone.utc)
    notes = [{"path": p.path, "line": None, "byte": None, "sequence_id": p.sequence_id,
              "reason": f"check --repair: {p.kind}: {p.detail}"
                        + (f" (derived step {p.step} removed)" if p.step else
                           " (sequence removed; re-ingest it)"),
              "stage": "check", "severity": "error", "at": now} for p in problems]
    updates["ingest_errors"] = pd.concat([tables["ingest_errors"], pd.DataFrame(notes)],
                                         ignore_index=True)
    store.commit(updates, message=f"check --repair: removed {len(bad_sequences)} sequence(s), "
                                  f"{len(bad_derived)} derived row(s)")
    if bad_sequences:
        report.repaired.append(f"removed sequences {', '.join(bad_sequences)} (and their "
                               "derived rows) from the catalogue")
    if bad_derived:
        report.repaired.append("removed derived rows " + ", ".join(f"{s} {t}" for s, t in bad_derived))
