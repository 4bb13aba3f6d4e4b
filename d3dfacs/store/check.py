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
``unreadable_chunk``   with ``deep``: a chunk that does not decode, whose bytes
                       do not match their CRC-32C, or whose CRC is not the one
                       recorded at write (a swapped or replayed chunk)
``rollback``           ``CURRENT`` is older than a version that was once
                       current, or does not chain to its parent's SHA-256
``link_out``           with ``deep``: a prefix, or a file in it, that is a
                       symbolic link leading out of the store
``duplicate_key``      two rows of a table share its key
``bad_name``           a ``derived.step`` (a model's name) that is not a plain
                       name (markup or path characters: tampering)
``uncatalogued``       a complete raw prefix of a sequence the catalogue lacks
                       (and has no ingest error for) that a catalogue version
                       once named: a lost update. One that no version ever
                       named is an unfinished write (an ingest stopped before
                       its commit): a note, not damage
=====================  =========================================================

A materialised subset that left its sequences' raw arrays in its parent
(``meshes:``; :func:`d3dfacs.store.subset.holds_raw`) is checked for what it holds:
those raw prefixes are not looked for, and a note says so.

Repair (:func:`repair_store`) holds the store's writer lock, plans first
(``plan_only`` prints the plan and changes nothing), never edits a file in
place and never deletes data: a damaged or rolled-back ``CURRENT`` or
table is fixed by publishing, as a new version, the newest version that
checks out; duplicate key rows keep their last row; damaged array prefixes
leave the catalogue (a sequence and everything derived from it, or one
``derived`` row) in a new version, with an ``ingest_errors`` row each, so a
rerun of ``ingest``/``run`` recomputes them, and are then moved under
``zarr/_quarantine/``. An uncatalogued sequence is reported with the
command that restores it (``d3dfacs ingest``).
"""
from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Iterable, Mapping

import pandas as pd
import pyarrow as pa

from . import schema as catalogue
from .schema import TABLE_NAMES
from ..errors import D3dfacsError, StoreError
from .subset import PARENT_ATTR, holds_raw
from ..names import DONE, NAME_RULE, is_step
from . import PUBLISHED, ROOT_ATTR, Store, _join, check_relative_path, manifest_sha256
from .integrity import chunk_array_dir, damaged_chunks, links_out, missing_objects
from ..runtime.progress import progress_bar

log = logging.getLogger(__name__)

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
    planned: list[str] = field(default_factory=list)
    #: Findings that are not damage (an output of the previous layout).
    notes: list[str] = field(default_factory=list)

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
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  plan: {r}" for r in self.planned]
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


def _catalogued_prefixes(tables: Mapping, raw: bool = True) -> list[tuple[str, str, str | None]]:
    """``(prefix, sequence_id, step)`` of every prefix the catalogue refers to
    (``step`` is None for a sequence's raw arrays) and the store holds: not
    the raw prefixes when ``raw`` is False (a subset that left them in its
    parent, :func:`d3dfacs.materialise.holds_raw`)."""
    found = []
    if "sequences" in tables and raw:
        for row in tables["sequences"].select(["sequence_id", "array_prefix"]).to_pylist():
            found.append((row["array_prefix"], row["sequence_id"], None))
    if "derived" in tables:
        for row in tables["derived"].select(["sequence_id", "step", "array_path", "status"]).to_pylist():
            if row["array_path"] and row["status"] == DONE:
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
    base = store.path("zarr", prefix)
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
    problems = []
    missing = missing_objects(fs, base, attrs)
    if missing:
        problems.append(Problem("missing_object", f"{where}/{missing[0]}",
                                f"{len(missing)} object(s) of the prefix's inventory are "
                                f"gone: {', '.join(missing[:5])}", sequence_id, step))
    fs.invalidate_cache(base)
    for key in sorted(p[len(base) + 1:] for p in fs.find(base) if p.endswith("zarr.json")):
        problem = _array_metadata_problem(fs, base, key, where)
        if problem is not None:
            problem.sequence_id, problem.step = sequence_id, step
            problems.append(problem)
    if deep:
        linked = links_out(store, prefix)
        if linked:
            return problems + [Problem("link_out", f"{where}/{linked[0]}".rstrip("/"),
                                       f"{len(linked)} symbolic link(s) leading out of the "
                                       "store (never written by d3dfacs; readers refuse them)",
                                       sequence_id, step)]
    if deep and not problems:
        crcs = attrs.get("crc32c") if isinstance(attrs.get("crc32c"), dict) else {}
        checksummed: dict[str, bool] = {}
        problems += [Problem("unreadable_chunk", f"{where}/{key}", reason, sequence_id, step)
                     for key, reason in damaged_chunks(fs, base, attrs, checksummed)]
        # Decoded: every array whose chunks no real CRC covers (no crc32c
        # codec: the recorded "CRC" of stores before issue 26 is its last 4 bytes).
        covered = {key for key in crcs if checksummed.get(chunk_array_dir(key))}
        problems += _deep_problems(store, prefix, sequence_id, step, checked=covered)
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


def _deep_problems(store: Store, prefix: str, sequence_id: str, step,
                   checked: set = frozenset()) -> list[Problem]:
    """Decode every chunk of the arrays whose chunks the CRC pass did not
    cover (arrays written before checksums, or without the crc32c codec)."""
    import zarr
    problems = []
    group = store.zarr_root[prefix]
    base = store.zarr_root[prefix].store_path.path.strip("/")
    for name, array in group.arrays():
        inside = array.store_path.path.strip("/")[len(base):].strip("/")
        if any(key.startswith(inside + "/") for key in checked):
            continue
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
            problems += _deep_problems(store, f"{prefix}/{name}", sequence_id, step,
                                       {k[len(name) + 1:] for k in checked
                                        if k.startswith(name + "/")})
    return problems


def check_store(url, *, storage_options: Mapping | None = None,
                deep: bool = False, progress: bool = False) -> CheckReport:
    """Check a store: catalogue, tables, Zarr root, every catalogued prefix.

    Parameters
    ----------
    url : str or path
    storage_options : dict, optional
    deep : bool
        Also decode every chunk of every catalogued array (reads all bytes).
    progress : bool
        A bar over the catalogued prefixes checked (``--deep`` reads every
        byte of each: minutes on a corpus).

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
    report.notes += store.lock_notes()
    report.problems += _rollback_problems(store, manifest)
    report.problems += _duplicate_problems(tables, manifest)
    report.problems += _name_problems(tables)
    try:
        attrs = json.loads(fs.cat_file(store.path("zarr", "zarr.json"))).get("attributes", {})
        if not isinstance(attrs.get(ROOT_ATTR), dict):
            raise ValueError(f"no {ROOT_ATTR!r} attribute")
    except (FileNotFoundError, ValueError, UnicodeDecodeError, AttributeError) as error:
        report.problems.append(Problem("zarr_root", "zarr/zarr.json", str(error) or "missing"))
        return report
    parent = attrs.get(PARENT_ATTR)
    prefixes = _catalogued_prefixes(tables, raw=holds_raw(parent))
    report.notes += _subset_notes(parent, tables)
    log.info("check %s: catalogue version %s, %d table(s); %d catalogued prefix(es)%s",
             url, manifest.get("version"), len(TABLE_NAMES), len(prefixes),
             ", decoding every chunk" if deep else "")
    label = "check --deep" if deep else "check"
    for prefix, sequence_id, step in progress_bar(label, iterable=prefixes, unit="prefix",
                                                  enabled=progress):
        found = _owned(_prefix_problems(store, prefix, sequence_id, step, deep), prefix)
        log.debug("check: %s %s", prefix, f"{len(found)} problem(s)" if found else "OK")
        report.problems += found
    report.checked["prefixes"] = len(prefixes)
    lost, unfinished = _uncatalogued(store, tables)
    report.problems += lost
    report.notes += unfinished
    report.notes += _layout_notes(store, prefixes)
    log.info("check %s: %d problem(s), %d note(s)", url, len(report.problems), len(report.notes))
    return report


def _subset_notes(parent, tables: Mapping) -> list[str]:
    """What a materialised subset left in its parent (not damage: never copied)."""
    if holds_raw(parent) or "sequences" not in tables:
        return []
    return [f"a {parent.get('stage')} subset of {parent.get('url')}: the raw arrays of its "
            f"{tables['sequences'].num_rows} sequence(s) stay there (never copied, so not "
            "checked here)"]


def _layout_notes(store: Store, prefixes) -> list[str]:
    """Registrations stored by the previous layout: a full-resolution ``warp``
    and no compact ``warp_field`` (readable as they are; a rerun compacts them)."""
    old: dict[str, int] = {}
    for prefix, _, step in prefixes:
        if step is None or step == "*":
            continue
        base = store.path("zarr", prefix)
        if store.fs.exists(f"{base}/warp/zarr.json") and not store.fs.exists(
                f"{base}/warp_field/zarr.json"):
            old[step] = old.get(step, 0) + 1
    def rerun(step: str) -> str:
        if step.startswith("global_"):
            return f"d3dfacs run STORE register_global --param method={step[len('global_'):]}"
        return f"d3dfacs run STORE {step}"
    return [f"{n} {step} output(s) of the previous layout (stored renderings, no warp_field): "
            f"readable as they are; '{rerun(step)}' recomputes them in the compact layout"
            for step, n in sorted(old.items())]


def _rollback_problems(store: Store, manifest: Mapping) -> list[Problem]:
    """CURRENT older than a version once current, or not chained to its parent."""
    problems = []
    newer = [v for v in store.version_numbers() if v > manifest["version"]
             and store.fs.exists(store.path("catalog", catalogue.version_dir(v), PUBLISHED))]
    if newer:
        problems.append(Problem("rollback", "catalog/CURRENT",
                                f"holds version {manifest['version']}, but version {max(newer)} "
                                "was published after it (CURRENT was replaced by an older "
                                "manifest)"))
    parent, expected = manifest.get("parent"), manifest.get("parent_sha256")
    if parent is not None and expected:
        try:
            found = manifest_sha256(store.read_version(int(parent)))
        except (FileNotFoundError, StoreError, ValueError):
            found = None  # the parent was garbage-collected: nothing to compare
        if found is not None and found != expected:
            problems.append(Problem("rollback", "catalog/CURRENT",
                                    f"parent version {parent} has SHA-256 {found[:12]}..., the "
                                    f"manifest says {expected[:12]}... (not the catalogue's history)"))
    return problems


def _name_problems(tables: Mapping) -> list[Problem]:
    """Subject and folder values that exports would turn into paths: each must
    be one plain name, and ``sequence_id`` exactly ``subject/folder``
    (:func:`d3dfacs.store.schema.sequence_name_problem`)."""
    problems = []
    if "sequences" not in tables:
        return problems
    for row in tables["sequences"].select(["sequence_id", "subject", "folder"]).to_pylist():
        problem = catalogue.sequence_name_problem(row["sequence_id"], row["subject"], row["folder"])
        if problem is not None:
            problems.append(Problem("bad_path", "catalog: sequences", problem,
                                    row["sequence_id"]))
    if "derived" in tables:  # steps (model names among them) reach paths and the viewer
        for row in tables["derived"].select(["sequence_id", "step"]).to_pylist():
            if not is_step(row["step"]):
                problems.append(Problem("bad_name", "catalog: derived",
                                        f"step {row['step']!r} is not a plain step name "
                                        f"(a transform's, or <kind>_<{NAME_RULE}>)",
                                        row["sequence_id"], row["step"]))
    return problems


def _duplicate_problems(tables: Mapping, manifest: Mapping) -> list[Problem]:
    problems = []
    for name, table in tables.items():
        key = catalogue.table_key(name)
        if not key or table.num_rows == 0:
            continue
        frame = table.select(key).to_pandas()
        duplicated = frame[frame.duplicated(keep=False)]
        if len(duplicated):
            first = duplicated.iloc[0].to_dict()
            problems.append(Problem("duplicate_key", f"catalog/{manifest['tables'][name]['path']}",
                                    f"{len(duplicated)} rows of {name!r} share a key "
                                    f"({', '.join(key)}), e.g. {first}",
                                    first.get("sequence_id")))
    return problems


def _uncatalogued(store: Store, tables: Mapping) -> tuple[list[Problem], list[str]]:
    """Complete raw prefixes of sequences the catalogue neither lists nor explains.

    One that some catalogue version on disk names is a lost update (a
    problem). One that no version ever named is an unfinished write (an
    ingest stopped between its arrays and its commit): the store is
    consistent, so it is a note naming its cleanup, not damage.
    """
    if "sequences" not in tables or "ingest_errors" not in tables:
        return [], []
    known = set(tables["sequences"].column("sequence_id").to_pylist())
    known |= {s for s in tables["ingest_errors"].column("sequence_id").to_pylist() if s}
    problems, unfinished, seen = [], [], set()
    named = None
    for prefix in store.array_prefixes():
        parts = prefix.split("/")
        sequence_id = f"{parts[1]}/{parts[2]}"
        if parts[3] != "raw" or sequence_id in known or sequence_id in seen:
            continue
        if not _prefix_complete(store, prefix):
            continue
        seen.add(sequence_id)
        named = store.named_prefixes() if named is None else named
        if prefix in named:
            problems.append(Problem("uncatalogued", f"zarr/{prefix}",
                                    "a complete ingest of this sequence is not in the catalogue "
                                    "(a lost update?); rerun 'd3dfacs ingest RAW STORE'",
                                    sequence_id))
        else:
            unfinished.append(sequence_id)
    notes = [f"unfinished writes (not damage): {len(unfinished)} sequence(s) written but never "
             f"committed, an ingest that stopped early ({', '.join(unfinished[:5])}); rerun "
             "'d3dfacs ingest RAW STORE' to catalogue them, or leave them: Store.gc removes "
             "uncommitted prefixes after its grace period"] if unfinished else []
    return problems, notes


def _prefix_complete(store: Store, prefix: str) -> bool:
    try:
        meta = json.loads(store.fs.cat_file(store.path("zarr", prefix, "zarr.json")))
    except (FileNotFoundError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and bool(meta.get("attributes", {}).get("complete"))


# -- repairing ----------------------------------------------------------------------

def _rollback_target(fs, root: str) -> dict | None:
    """The newest catalogue version whose manifest and tables all check out."""
    store = Store("", fs, root, "r", None)
    for version in reversed(store.version_numbers()):
        manifest, problem = _read_manifest(fs, root, f"{catalogue.version_dir(version)}/MANIFEST.json")
        if problem is None and not _manifest_problems(fs, root, manifest, f"v{version}")[0]:
            return manifest
    return None


def _plan_rollback(fs, root: str, reason: str, report: CheckReport) -> dict:
    target = _rollback_target(fs, root)
    if target is None:
        raise StoreError(f"{report.url}: no intact catalogue version to roll back to ({reason})")
    report.planned.append(f"publish catalogue version {target['version']} again as a new "
                          f"version ({reason})")
    return target


def _publish_rollback(store: Store, target: Mapping, reason: str, report: CheckReport) -> None:
    fs, root = store.fs, store.root
    with store.lock():
        numbers = store.version_numbers() + [target["version"]]
        current, _ = _read_manifest(fs, root, "CURRENT")
        if current is not None:  # its folder may be gone: do not reuse its number
            numbers.append(current["version"])
        version = max(numbers) + 1
        manifest = catalogue.make_manifest(
            version, target["tables"], parent=target["version"],
            message=f"check --repair: restored v{target['version']} ({reason})")
        manifest["parent_sha256"] = manifest_sha256(target)
        store.publish(manifest)
    report.repaired.append(f"catalogue rolled back to version {target['version']} "
                           f"(published as {version}): {reason}")


CATALOGUE_KINDS = {"current", "version_missing", "table_missing", "table_checksum",
                   "table_unreadable", "table_schema", "rollback"}


def repair_store(url, *, storage_options: Mapping | None = None, deep: bool = False,
                 plan_only: bool = False, lock_timeout: float = 3600.0,
                 on_lock_wait=None, progress: bool = False) -> CheckReport:
    """Check, then repair: restore the newest intact catalogue version past
    damaged tables or a rollback, drop duplicate key rows, take damaged
    prefixes out of the catalogue and move them to quarantine.

    Parameters
    ----------
    plan_only : bool
        Only fill ``report.planned`` with what would be done; change nothing.
    lock_timeout : float
        Seconds to wait for the store's writer lock (a running ``ingest`` or
        ``run`` holds it; repair never rewrites tables beside one).
    on_lock_wait : callable, optional
        Called with the holder's description if the lock is taken.
    progress : bool
        As :func:`check_store`'s.

    Returns
    -------
    CheckReport
        The findings of the first check, with ``planned`` (and, unless
        ``plan_only``, ``repaired``) listing the actions. Check again to
        confirm (``check_store(url).ok``).
    """
    url, fs, root = Store._resolve(url, storage_options)
    store = Store(str(url), fs, root, "r+", storage_options)
    with store.run_lock(timeout=lock_timeout, on_wait=on_lock_wait):
        report = check_store(url, storage_options=storage_options, deep=deep, progress=progress)
        catalogue_damage = [p for p in report.problems if p.kind in CATALOGUE_KINDS
                            or (p.kind == "bad_path" and p.path.startswith("catalog/"))]
        problems = report.problems
        if catalogue_damage:
            reason = "; ".join(f"{p.kind} {p.path}" for p in catalogue_damage[:3])
            target = _plan_rollback(fs, root, reason, report)
            if plan_only:
                return report  # the rest depends on the restored version
            _publish_rollback(store, target, reason, report)
            problems = check_store(url, storage_options=storage_options, deep=deep).problems
        if any(p.kind == "zarr_root" for p in problems):
            raise StoreError(f"{url}: zarr/zarr.json is damaged; restore it from a backup "
                             "(check does not rewrite the root group)")
        for problem in problems:
            if problem.kind == "uncatalogued":
                report.planned.append(f"left for you: {problem.sequence_id}: {problem.detail}")
        fixable = [p for p in problems if p.kind != "uncatalogued"]
        if fixable:
            _quarantine(Store.open(url, storage_options=storage_options, mode="r+"),
                        fixable, report, plan_only)
    return report


def _removals(tables: Mapping, bad_sequences, bad_derived) -> dict:
    """The tables without the rows of ``bad_sequences`` and ``bad_derived``,
    and without duplicate key rows (the last of each key is kept)."""
    updates = {}
    for name in ("sequences", "frames", "au_codes", "annotations", "derived"):
        frame = tables[name]
        keep = ~frame["sequence_id"].isin(bad_sequences)
        if name == "derived" and bad_derived:
            keep &= ~pd.MultiIndex.from_frame(frame[["sequence_id", "step"]]).isin(bad_derived)
        keep &= ~frame.duplicated(catalogue.table_key(name), keep="last")
        if not keep.all():
            updates[name] = frame[keep]
    return updates


def _quarantine(store: Store, problems: Iterable[Problem], report: CheckReport,
                plan_only: bool = False) -> None:
    problems = list(problems)
    bad_sequences = sorted({p.sequence_id for p in problems if p.step is None and p.sequence_id
                            and p.kind != "duplicate_key"})
    bad_derived = sorted({(p.sequence_id, p.step) for p in problems if p.step is not None})
    tables = {name: store.table(name) for name in TABLE_NAMES if name != "subjects"}
    updates = _removals(tables, bad_sequences, bad_derived)
    now = datetime.now(timezone.utc)
    notes = [{"path": p.path, "line": None, "byte": None, "sequence_id": p.sequence_id,
              "reason": f"check --repair: {p.kind}: {p.detail}"
                        + (f" (derived step {p.step} removed)" if p.step else
                           " (sequence removed; re-ingest it)" if p.kind != "duplicate_key"
                           else " (the last row of each key kept)"),
              "stage": "check", "severity": "error", "at": now} for p in problems]
    # Arrow, not pandas: the nullable integer columns (line, byte) stay integers.
    updates["ingest_errors"] = pa.concat_tables([store.arrow_table("ingest_errors"),
                                                 catalogue.conform("ingest_errors", notes)])
    moves = sorted({p.prefix for p in problems if p.prefix is not None and p.kind != "bad_path"
                    and store.fs.exists(store.path("zarr", p.prefix))})
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    report.planned += [f"commit a catalogue version without sequences {', '.join(bad_sequences) or '-'}"
                       f" and derived rows {', '.join(f'{s} {t}' for s, t in bad_derived) or '-'}"
                       f", without duplicate key rows, with {len(notes)} ingest_errors row(s)"]
    report.planned += [f"move zarr/{prefix} to zarr/{QUARANTINE}/{stamp}/{prefix}" for prefix in moves]
    if plan_only:
        return
    # The catalogue first: if the moves are interrupted, nothing visible names them.
    store.commit(updates, message=f"check --repair: removed {len(bad_sequences)} sequence(s), "
                                  f"{len(bad_derived)} derived row(s)")
    for prefix in moves:
        store.fs.mv(store.path("zarr", prefix), store.path("zarr", QUARANTINE, stamp, prefix),
                    recursive=True)
        report.repaired.append(f"moved zarr/{prefix} to zarr/{QUARANTINE}/{stamp}/{prefix}")
    if bad_sequences:
        report.repaired.append(f"removed sequences {', '.join(bad_sequences)} (and their "
                               "derived rows) from the catalogue")
    if bad_derived:
        report.repaired.append("removed derived rows " + ", ".join(f"{s} {t}" for s, t in bad_derived))
    if any(p.kind == "duplicate_key" for p in problems):
        report.repaired.append("dropped duplicate key rows (kept the last of each key)")
